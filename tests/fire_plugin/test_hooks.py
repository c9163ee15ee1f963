"""The three hook implementations compose the plugin core exactly."""

import math

import pytest
import torch

from fire_plugin.hooks import ADVANTAGES, LOSS_TERMS, REWARD_HOOKS, PSDLossTerm
from fire_plugin.psd import PSDBatch, teacher_topk
from fire_plugin.reward import REWARDS
from fire_plugin.settings import FireSettings

GT = [[float(i), 0.0] for i in range(1, 7)]
EXACT = "<answer>(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)</answer>"
OFF1 = "<answer>(1, 1), (2, 1), (3, 1), (4, 1), (5, 1), (6, 1)</answer>"  # msd 1 -> 0.5


def test_reward_hook_batches_compute_score():
    hook = REWARD_HOOKS.get("score_function")("trajectory")
    out = hook([EXACT, OFF1, "garbage"], [GT, GT, GT])
    assert out.scores.tolist() == [1.0, 0.5, 0.0]
    assert out.valid.tolist() == [True, True, False]
    assert out.extras["l2"][:2] == [0.0, 1.0] and math.isnan(out.extras["l2"][2])
    with pytest.raises(KeyError, match="unknown reward 'nope'"):
        REWARD_HOOKS.get("score_function")("nope")
    with pytest.raises(ValueError, match="2 responses but 1"):
        hook([EXACT, EXACT], [GT])


def test_other_task_reward_plugs_in_by_name():
    REWARDS.register("always_half", lambda ds, text, gt, info=None: {"score": 0.5, "valid": True})
    out = REWARD_HOOKS.get("score_function")("always_half")(["x"], [GT])
    assert out.scores.tolist() == [0.5]


def test_advantage_hooks():
    # group 0 all fail (0,0,0,0) with validity 1 (e.g. valid but far); group 1 mixed; group 2 perfect
    rewards = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    valid = torch.ones(3, 4, dtype=torch.bool)
    grpo = ADVANTAGES.get("grpo")()(rewards, valid)
    fire = ADVANTAGES.get("fire_grpo")()(rewards, valid)
    torch.testing.assert_close(grpo.advantages, fire.advantages)
    # group 1: mean 0.5, population std 0.5 -> advantages +-0.5/(0.5+1e-6)
    assert grpo.advantages[1, 1].item() == pytest.approx(0.5 / (0.5 + 1e-6))
    assert grpo.routed.tolist() == [False, False, False]
    # means [0, .5, 1] -> Q0.3 = 0.3; stds [0, .5, 0] -> Q0.3 = 0: only group 0 is routed
    assert fire.routed.tolist() == [True, False, False]


def test_psd_term_adds_lambda_times_psd_only_for_routed_tokens():
    torch.manual_seed(0)
    V, k = 17, 16
    student = torch.randn(2, 3, V, requires_grad=True)  # B=2 responses, T=3 tokens
    teacher = torch.randn(2, 3, V)
    answer = torch.tensor([[False, True, True], [True, False, False]])
    routed = torch.tensor([True, True])
    ids, logp = teacher_topk(teacher[answer], k)
    term = LOSS_TERMS.get("psd")(FireSettings(psd_lambda=0.1, jsd_beta=0.5, jsd_cap=10.0))  # cap off: plain JSD
    policy = torch.tensor(2.0)
    loss, metrics = term(policy, student[answer], PSDBatch(answer, routed, torch.tensor([0, 0]), 3, ids, logp))
    # V = 17 with top-16 + residual is exact: the full-vocabulary JSD, averaged over 3 tokens
    ps, pt = torch.softmax(student[answer], -1), torch.softmax(teacher[answer], -1)
    m = 0.5 * ps + 0.5 * pt
    jsd = 0.5 * (ps * (ps / m).log()).sum(-1) + 0.5 * (pt * (pt / m).log()).sum(-1)
    assert metrics["psd_tokens"] == 3
    assert loss.item() == pytest.approx(2.0 + 0.1 * jsd.mean().item(), rel=1e-5)
    loss.backward()
    assert student.grad[0, 0].abs().sum() == 0  # non-answer token: no PSD gradient


def test_psd_term_with_nothing_routed_is_the_policy_loss_with_graph():
    student = torch.randn(2, 0, 5, requires_grad=True).reshape(0, 5)
    term = PSDLossTerm()
    policy = torch.tensor(1.5, requires_grad=True)
    loss, metrics = term(
        policy,
        student,
        PSDBatch(
            torch.zeros(2, 3, dtype=torch.bool),
            torch.tensor([False, False]),
            torch.tensor([0, 1]),
            0,
            torch.zeros(0, 16, dtype=torch.long),
            torch.zeros(0, 16),
        ),
    )
    assert loss.item() == 1.5 and metrics["psd_tokens"] == 0
    loss.backward()
    assert policy.grad.item() == 1.0


def test_hooks_take_the_settings_object_under_the_config_names():
    """One knob, one name from YAML to the math: the recipe's composed ``algorithm`` section is read
    by ``FireSettings.of`` and handed to the hooks as it is; the old keyword spellings are refused."""
    from fire_plugin.settings import PAPER
    from recipe.fire_vla.config import as_config, compose_config

    alg = as_config(
        compose_config(["algorithm.route_quantile=0.5", "algorithm.jsd_cap=0.04", "algorithm.psd_lambda=0.3"])
    ).algorithm
    settings = FireSettings.of(alg)
    assert (settings.route_quantile, settings.jsd_cap, settings.psd_lambda) == (0.5, 0.04, 0.3)
    assert FireSettings.of({name: getattr(PAPER, name) for name in vars(PAPER)}) == PAPER
    term, adv = LOSS_TERMS.get("psd")(settings), ADVANTAGES.get("fire_grpo")(settings)
    assert term.settings is settings and adv.settings is settings
    rewards = torch.tensor([[0.5, 0.3], [0.1, 0.1], [0.9, 0.7], [0.0, 0.0]])
    assert adv(rewards, rewards > 0).routed.tolist() == [False, True, False, False]  # q = 0.5, not 0.3
    for factory, old in (
        (LOSS_TERMS.get("psd"), {"lam": 0.3}),
        (ADVANTAGES.get("fire_grpo"), {"quantile": 0.5}),
        (ADVANTAGES.get("grpo"), {"eps": 1e-6}),
    ):
        with pytest.raises(TypeError, match="unexpected keyword"):
            factory(**old)
