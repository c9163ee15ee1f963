"""Clipped GRPO policy loss and the hybrid loss (Eq. 8)."""

import math

import pytest
import torch

from fire_plugin.losses import grpo_policy_loss, hybrid_loss

# 2 x 3 example, clip .2 -> ratio range [.8, 1.2]; the last token of row 1 is padding.
RATIOS = [[1.0, 1.5, 0.5], [0.9, 1.1, 3.0]]
ADV = [1.0, -2.0]
MASK = [[1, 1, 1], [1, 1, 0]]


def example(requires_grad=False):
    old = torch.tensor([[-1.0, -1.0, -1.0], [-2.0, -2.0, -2.0]], dtype=torch.float64)
    new = (old + torch.tensor(RATIOS, dtype=torch.float64).log()).requires_grad_(requires_grad)
    return new, old, torch.tensor(ADV, dtype=torch.float64), torch.tensor(MASK, dtype=torch.bool)


def test_grpo_loss_hand_computation_with_one_clipped_token():
    # token loss = max(-A r, -A clip(r, .8, 1.2)):
    #   row 0, A = +1: r=1.0 -> max(-1, -1) = -1;  r=1.5 -> max(-1.5, -1.2) = -1.2 (clipped active);
    #                  r=0.5 -> max(-.5, -.8) = -.5 (outside the range, but the unclipped term wins)
    #   row 1, A = -2: r=0.9 -> 1.8;  r=1.1 -> 2.2;  r=3.0 is padding (masked out)
    # token mean: (-1 - 1.2 - .5 + 1.8 + 2.2) / 5 = 1.3 / 5 = .26
    new, old, adv, mask = example(requires_grad=True)
    loss, metrics = grpo_policy_loss(new, old, adv, mask)
    assert loss.item() == pytest.approx(0.26, abs=1e-12)
    assert metrics["clip_fraction"] == pytest.approx(1 / 5)
    assert metrics["ratio_mean"] == pytest.approx((1.0 + 1.5 + 0.5 + 0.9 + 1.1) / 5)  # = 1.0
    # approx_kl = mean(r - 1 - ln r) = (0 + .094535 + .193147 + .005361 + .004690) / 5
    assert metrics["approx_kl"] == pytest.approx(0.05954648166, abs=1e-10)
    assert metrics["response_tokens"] == 5.0
    assert all(isinstance(v, float) for v in metrics.values())
    # d loss / d logp = -A r / 5 where the unclipped term is active, 0 where clipped/padded:
    # row 0: -1/5, 0, -.5/5;  row 1: 2 * .9 / 5, 2 * 1.1 / 5, 0
    loss.backward()
    expected = torch.tensor([[-0.2, 0.0, -0.1], [0.36, 0.44, 0.0]], dtype=torch.float64)
    assert torch.allclose(new.grad, expected, atol=1e-12)


def test_asymmetric_clip_and_per_token_advantages():
    # clip_ratio_high = .6 -> range [.8, 1.6]: r = 1.5 is no longer clipped, its loss is -1.5:
    # (-1 - 1.5 - .5 + 1.8 + 2.2) / 5 = 1.0 / 5 = .2, no clipped token.
    new, old, adv, mask = example()
    loss, metrics = grpo_policy_loss(new, old, adv, mask, clip_ratio_high=0.6)
    assert loss.item() == pytest.approx(0.2, abs=1e-12)
    assert metrics["clip_fraction"] == 0.0
    # [B, T] advantages equal to the broadcast [B] ones give the same loss
    per_token = adv[:, None].expand(2, 3).clone()
    assert grpo_policy_loss(new, old, per_token, mask)[0].item() == pytest.approx(0.26, abs=1e-12)


def test_k3_kl_penalty_to_reference():
    # ref - logp = ln 2 on token (0, 0) only: k3 = 2 - ln 2 - 1 = .3068528194; with kl_coef .1
    # the loss grows by .1 * .3068528194 / 5 = .0061370564.
    new, old, adv, mask = example()
    ref = new.detach().clone()
    ref[0, 0] += math.log(2.0)
    loss, metrics = grpo_policy_loss(new, old, adv, mask, kl_coef=0.1, ref_logprobs=ref)
    assert loss.item() == pytest.approx(0.26 + 0.0061370564, abs=1e-10)
    assert metrics["ref_kl"] == pytest.approx(0.3068528194 / 5, abs=1e-10)
    # off by default: a reference alone is only measured
    assert grpo_policy_loss(new, old, adv, mask, ref_logprobs=ref)[0].item() == pytest.approx(0.26)


def test_micro_batches_with_global_normalizer_sum_to_minibatch_loss():
    # row 0 alone: -2.7 / 5 = -.54; row 1 alone: 4.0 / 5 = .8; sum .26
    new, old, adv, mask = example()
    parts = [grpo_policy_loss(new[s], old[s], adv[s], mask[s], normalizer=5)[0] for s in (slice(0, 1), slice(1, 2))]
    assert [p.item() for p in parts] == pytest.approx([-0.54, 0.8], abs=1e-12)
    assert sum(parts).item() == pytest.approx(0.26, abs=1e-12)


def test_empty_mask_gives_zero_in_graph():
    new, old, adv, _ = example(requires_grad=True)
    with torch.no_grad():
        new[0, 0] = math.nan  # padding garbage must not leak in
    loss, metrics = grpo_policy_loss(new, old, adv, torch.zeros(2, 3, dtype=torch.bool))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.equal(new.grad, torch.zeros(2, 3, dtype=torch.float64))
    assert metrics["clip_fraction"] == 0.0 and metrics["response_tokens"] == 0.0


def test_grpo_loss_bad_input():
    new, old, adv, mask = example()
    with pytest.raises(ValueError, match="ref_logprobs: required"):
        grpo_policy_loss(new, old, adv, mask, kl_coef=0.1)
    with pytest.raises(ValueError, match="old_logprobs: shape"):
        grpo_policy_loss(new, old[:, :2], adv, mask)
    with pytest.raises(ValueError, match="advantages"):
        grpo_policy_loss(new, old, adv[:1], mask)
    with pytest.raises(ValueError, match="normalizer"):
        grpo_policy_loss(new, old, adv, mask, normalizer=3)
    with pytest.raises(ValueError, match="clip ratios"):
        grpo_policy_loss(new, old, adv, mask, clip_ratio=1.5)


# ---------------------------------------------------------------- hybrid_loss, Eq. 8


def test_hybrid_loss_routed_and_not_routed():
    grpo = torch.tensor(0.26, requires_grad=True)
    psd = torch.tensor(0.038, requires_grad=True)
    # routed: .26 + .1 * .038 = .2638
    assert hybrid_loss(grpo, psd, lam=0.1, any_routed=True).item() == pytest.approx(0.2638)
    assert hybrid_loss(grpo, psd, lam=0.5, any_routed=torch.tensor(True)).item() == pytest.approx(0.279)
    # not routed: .26, and the PSD term stays in the graph with a zero gradient
    total = hybrid_loss(grpo, psd, lam=0.1, any_routed=False)
    assert total.item() == pytest.approx(0.26)
    total.backward()
    assert grpo.grad.item() == 1.0
    assert psd.grad is not None and psd.grad.item() == 0.0
    with pytest.raises(ValueError, match="lam"):
        hybrid_loss(grpo, psd, lam=-1.0)
