"""Compact distributions, capped token JSD (Eq. 6) and PSD aggregation (Eq. 7)."""

import math

import pytest
import torch

from fire_plugin.psd import (
    PSDBatch,
    capped_jsd,
    compact_distributions,
    compact_from_topk,
    psd_loss,
    routed_answer_tokens,
    teacher_topk,
)

LN2 = math.log(2.0)


def full_vocab_jsd(student_logits, teacher_logits, beta=0.5):
    """Reference JSD over the whole vocabulary, written out directly (float64)."""
    p = torch.softmax(student_logits.double(), -1)
    q = torch.softmax(teacher_logits.double(), -1)
    m = beta * p + (1 - beta) * q
    return beta * (p * (p / m).log()).sum(-1) + (1 - beta) * (q * (q / m).log()).sum(-1)


# ---------------------------------------------------------------- compact distributions


def test_compact_distributions_hand_example():
    # Teacher probs (.1, .4, .2, .3): top-2 ids (1, 3), logprobs ln .4, ln .3, residual .3.
    # Uniform student: .25 at each id, residual 1 - .5 = .5.
    teacher = torch.tensor([0.1, 0.4, 0.2, 0.3], dtype=torch.float64).log()
    student = torch.zeros(4, dtype=torch.float64)
    ids, logprobs = teacher_topk(teacher, top_k=2)
    assert ids.tolist() == [1, 3] and ids.dtype == torch.int64
    assert logprobs.tolist() == pytest.approx([math.log(0.4), math.log(0.3)], abs=1e-12)
    p_s, p_t = compact_distributions(student, teacher, top_k=2)
    assert p_s.tolist() == pytest.approx([0.25, 0.25, 0.5], abs=1e-12)
    assert p_t.tolist() == pytest.approx([0.4, 0.3, 0.3], abs=1e-12)


def test_probabilities_come_from_full_vocab_softmax_not_renormalised():
    # Student logits (0, 0, ln 2, 0): softmax (.2, .2, .4, .2). At teacher top-1 id 2 the student
    # bin is .4 (a renormalised top-k would give 1.0) and the residual .6.
    teacher = torch.tensor([0.0, 0.0, 5.0, 0.0], dtype=torch.float64)
    student = torch.tensor([0.0, 0.0, math.log(2.0), 0.0], dtype=torch.float64)
    p_s, _ = compact_distributions(student, teacher, top_k=1)
    assert p_s.tolist() == pytest.approx([0.4, 0.6], abs=1e-12)


def test_tie_break_goes_to_lower_id():
    # All 20 logits equal: the top 16 are ids 0..15.
    assert teacher_topk(torch.zeros(20), top_k=16)[0].tolist() == list(range(16))
    # 5 (id 1) and 3 (id 6) are above; the four tied 1.0's (ids 2, 3, 4, 5) compete for the
    # last slot: id 2. Output order: decreasing logit, then increasing id.
    logits = torch.tensor([[0.0, 5.0, 1.0, 1.0, 1.0, 1.0, 3.0], [1.0, 1.0, 2.0, 0.0, 2.0, 2.0, 1.0]])
    ids, _ = teacher_topk(logits, top_k=3)
    assert ids.tolist() == [[1, 6, 2], [2, 4, 5]]
    ids, _ = teacher_topk(logits, top_k=5)
    assert ids.tolist() == [[1, 6, 2, 3, 4], [2, 4, 5, 0, 1]]


def test_streaming_form_matches_in_chunks():
    # The teacher worker computes top-k per micro-batch; concatenating its (ids, logprobs)
    # must reproduce the one-shot compact distributions.
    gen = torch.Generator().manual_seed(0)
    student = torch.randn(4, 5, 40, generator=gen)
    teacher = torch.randn(4, 5, 40, generator=gen)
    chunks = [teacher_topk(teacher[i : i + 2]) for i in (0, 2)]
    ids = torch.cat([c[0] for c in chunks])
    logprobs = torch.cat([c[1] for c in chunks])
    p_s, p_t = compact_from_topk(student, ids, logprobs)
    q_s, q_t = compact_distributions(student, teacher)
    assert p_s.shape == (4, 5, 17)
    assert torch.equal(p_s, q_s) and torch.equal(p_t, q_t)


def test_compact_equals_full_vocab_when_v_is_top_k_plus_one():
    # V = 17, k = 16: the residual bucket is exactly the one remaining token.
    gen = torch.Generator().manual_seed(1)
    student = 3 * torch.randn(64, 17, generator=gen, dtype=torch.float64)
    teacher = 3 * torch.randn(64, 17, generator=gen, dtype=torch.float64)
    compact = capped_jsd(*compact_distributions(student, teacher, top_k=16), cap=math.inf)
    assert torch.allclose(compact, full_vocab_jsd(student, teacher), atol=1e-12)


@pytest.mark.parametrize("top_k", [1, 4, 16])
def test_compact_jsd_never_exceeds_full_vocab_jsd_nor_ln2(top_k):
    # Merging bins cannot increase an f-divergence (data-processing inequality); JSD <= ln 2.
    gen = torch.Generator().manual_seed(top_k)
    student = 4 * torch.randn(256, 100, generator=gen, dtype=torch.float64)
    teacher = 4 * torch.randn(256, 100, generator=gen, dtype=torch.float64)
    compact = capped_jsd(*compact_distributions(student, teacher, top_k=top_k), cap=math.inf)
    full = full_vocab_jsd(student, teacher)
    assert bool((compact <= full + 1e-12).all())
    assert bool((compact <= LN2 + 1e-12).all()) and bool((compact >= 0).all())
    assert bool((full - compact).max() > 1e-3)  # the inequality is not trivially an equality


def test_residual_is_nonnegative_and_matches_one_minus_sum():
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(32, 50, generator=gen, dtype=torch.float64)
    p_s, p_t = compact_distributions(logits, logits.flip(-1), top_k=16)
    for p in (p_s, p_t):
        assert torch.allclose(p[..., -1], 1 - p[..., :-1].sum(-1), atol=1e-12)
        assert bool((p[..., -1] > 0).all())
    # Peaked float32 teacher: top-1 mass rounds to 1 and the residual is clamped at 0, never < 0.
    peaked = torch.zeros(3, 1000)
    peaked[:, 7] = 100.0
    _, p_t = compact_distributions(torch.zeros(3, 1000), peaked, top_k=1)
    assert bool((p_t[:, -1] >= 0).all()) and p_t[:, -1].max().item() < 1e-6
    # k = V: nothing is left over; the bucket is 0 up to rounding of the top-k sum, never < 0.
    p_s, p_t = compact_distributions(logits[:, :8], logits[:, 8:16], top_k=8)
    for p in (p_s, p_t):
        assert bool((p[:, -1] >= 0).all()) and p[:, -1].max().item() < 1e-15


def test_low_precision_logits_give_float32_distributions():
    p_s, p_t = compact_distributions(
        torch.zeros(2, 30, dtype=torch.bfloat16), torch.zeros(2, 30, dtype=torch.bfloat16), top_k=16
    )
    assert p_s.dtype == torch.float32 and p_t.dtype == torch.float32
    assert p_s[0, -1].item() == pytest.approx(14 / 30, abs=1e-6)


def test_compact_bad_input():
    with pytest.raises(ValueError, match="top_k"):
        teacher_topk(torch.zeros(5), top_k=6)
    with pytest.raises(ValueError, match="differ in shape"):
        compact_distributions(torch.zeros(2, 5), torch.zeros(2, 6), top_k=2)
    with pytest.raises(ValueError, match="ids must lie"):
        compact_from_topk(torch.zeros(5), torch.tensor([5]), torch.tensor([0.0]))
    with pytest.raises(ValueError, match="NaN"):
        teacher_topk(torch.tensor([0.0, math.nan]), top_k=1)


# ---------------------------------------------------------------- capped_jsd, Eq. 6


def test_capped_jsd_hand_values():
    # P_S = (1, 0), P_T = (0, 1), beta = .5: M = (.5, .5); KL(P_S||M) = ln 2 = KL(P_T||M),
    # J = ln 2 = .693147. With the cap .05 the value is .05.
    p_s, p_t = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    assert capped_jsd(p_s, p_t, cap=math.inf).item() == pytest.approx(LN2, abs=1e-7)
    assert capped_jsd(p_s, p_t).item() == pytest.approx(0.05, abs=1e-9)
    # P_S = (.5, .5), P_T = (1, 0): M = (.75, .25);
    # KL(P_S||M) = .5 ln(.5/.75) + .5 ln(.5/.25) = .5 ln(4/3); KL(P_T||M) = ln(4/3);
    # J = .25 ln(4/3) + .5 ln(4/3) = .75 ln(4/3) = .2157615543.
    j = capped_jsd(torch.tensor([0.5, 0.5]), torch.tensor([1.0, 0.0]), cap=math.inf)
    assert j.item() == pytest.approx(0.2157615543, abs=1e-7)
    # beta = .25 fixes which side M weighs: M = .25 P_S + .75 P_T = (.25, .75);
    # J = .25 ln(1/.25) + .75 ln(1/.75) = .25 ln 4 + .75 ln(4/3) = .5623351446
    # (the swapped mixture (.75, .25) would give 1.1116).
    j = capped_jsd(p_s, p_t, beta=0.25, cap=math.inf)
    assert j.item() == pytest.approx(0.5623351446, abs=1e-7)


def test_zero_bins_give_finite_gradients():
    p_s = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.5, 0.0]], requires_grad=True)
    p_t = torch.tensor([[0.0, 1.0, 0.0], [0.5, 0.0, 0.5]])
    capped_jsd(p_s, p_t, cap=math.inf).sum().backward()
    assert bool(torch.isfinite(p_s.grad).all())
    # through the logits with k = V (residual exactly 0 on both sides)
    student = torch.randn(4, 6, requires_grad=True)
    d = capped_jsd(*compact_distributions(student, torch.randn(4, 6), top_k=6), cap=math.inf)
    d.sum().backward()
    assert bool(torch.isfinite(student.grad).all()) and student.grad.abs().sum() > 0


def test_capped_tokens_get_exactly_zero_gradient_and_teacher_none():
    # Row 0: student close to teacher (J < .05); row 1: far apart (J > .05, capped).
    teacher = torch.tensor([[2.0, 1.0, 0.0, -1.0, 0.5], [4.0, 0.0, 0.0, 0.0, 0.0]], requires_grad=True)
    student = torch.tensor([[2.1, 1.0, 0.0, -1.0, 0.5], [0.0, 0.0, 0.0, 0.0, 4.0]], requires_grad=True)
    p_s, p_t = compact_distributions(student, teacher, top_k=2)
    assert not p_t.requires_grad
    uncapped = capped_jsd(p_s, p_t, cap=math.inf)
    assert uncapped[0].item() < 0.05 < uncapped[1].item()
    d = capped_jsd(p_s, p_t)
    assert d[1].item() == pytest.approx(0.05)
    d.sum().backward()
    assert torch.equal(student.grad[1], torch.zeros(5))
    assert student.grad[0].abs().sum().item() > 0
    assert teacher.grad is None


def test_capped_jsd_bad_input():
    with pytest.raises(ValueError, match="equal shape"):
        capped_jsd(torch.ones(3), torch.ones(4))
    with pytest.raises(ValueError, match="beta"):
        capped_jsd(torch.ones(3), torch.ones(3), beta=1.0)
    with pytest.raises(ValueError, match="cap"):
        capped_jsd(torch.ones(3), torch.ones(3), cap=0.0)


# ---------------------------------------------------------------- psd_loss, Eq. 7

DIV = [[0.01, 0.02, 0.03, 0.04], [0.05, 0.05, 0.05, 0.05], [0.04, 0.00, 0.02, 0.01]]
MASK = [[0, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 1]]
GROUPS = [0, 0, 1]
ROUTED = [True, True, False]  # group 0 routed (z broadcast to both of its responses)


def psd_inputs(requires_grad=False):
    return (
        torch.tensor(DIV, dtype=torch.float64, requires_grad=requires_grad),
        torch.tensor(MASK, dtype=torch.bool),
        torch.tensor(GROUPS),
        torch.tensor(ROUTED),
    )


def batch(mask, groups, routed, normalizer=None):
    """The typed batch over these rows; D_B defaults to their own routed answer tokens."""
    own = routed_answer_tokens(list(mask), routed.tolist())
    return PSDBatch(mask, routed, groups, own if normalizer is None else normalizer)


def test_psd_loss_hand_example_is_token_weighted():
    # Routed answer tokens: response 0 -> .02 + .03 + .04 = .09 (3 tokens), response 1 ->
    # .05 + .05 = .10 (2 tokens); response 2 is not routed. D_B = 5, L = .19 / 5 = .038.
    # Eq. 7 nested: l_00 = .03, l_01 = .05, l_0 = (3 * .03 + 2 * .05) / 5 = .038, L = 5 * .038 / 5.
    # Averaging per response first would give (.03 + .05) / 2 = .04 instead.
    div, mask, groups, routed = psd_inputs(requires_grad=True)
    loss = psd_loss(div, batch(mask, groups, routed))
    assert loss.item() == pytest.approx(0.038, abs=1e-12)
    assert loss.item() != pytest.approx(0.04, abs=1e-6)
    loss.backward()
    # each routed answer token has weight 1 / D_B = .2, everything else 0
    expected = [[0, 0.2, 0.2, 0.2], [0.2, 0.2, 0, 0], [0, 0, 0, 0]]
    assert torch.allclose(div.grad, torch.tensor(expected, dtype=torch.float64), atol=1e-15)
    assert routed_answer_tokens(list(mask), routed.tolist()) == 5 and batch(mask, groups, routed).tokens == 5


def test_micro_batches_with_global_normalizer_sum_to_minibatch_loss():
    # Split: [response 0] and [responses 1, 2]; D_B = 3 + 2 = 5 from routed_answer_tokens.
    # .09 / 5 + .10 / 5 = .018 + .020 = .038.
    div, mask, groups, routed = psd_inputs()
    parts = [slice(0, 1), slice(1, 3)]
    total = sum(routed_answer_tokens(list(mask[s]), routed[s].tolist()) for s in parts)
    assert total == 5
    losses = [psd_loss(div[s], batch(mask[s], groups[s], routed[s], normalizer=total)) for s in parts]
    assert [x.item() for x in losses] == pytest.approx([0.018, 0.020], abs=1e-12)
    assert sum(losses).item() == pytest.approx(psd_loss(div, batch(mask, groups, routed)).item(), abs=1e-12)
    # a micro-batch with no routed tokens still returns a 0 in the graph
    assert psd_loss(div[2:], batch(mask[2:], groups[2:], routed[2:], normalizer=total)).item() == 0.0


def test_no_routed_response_gives_zero_with_graph_intact():
    div, mask, groups, _ = psd_inputs(requires_grad=True)
    with torch.no_grad():
        div[2, 0] = math.nan  # garbage outside the mask must not leak in
    mask[2, 0] = False
    loss = psd_loss(div, batch(mask, groups, torch.zeros(3, dtype=torch.bool)))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.equal(div.grad, torch.zeros(3, 4, dtype=torch.float64))


def test_psd_loss_bad_input():
    div, mask, groups, routed = psd_inputs()
    with pytest.raises(ValueError, match="group 0 disagree"):
        batch(mask, groups, torch.tensor([True, False, False]))
    with pytest.raises(ValueError, match="normalizer 4 is smaller than this micro-batch's 5 routed answer tokens"):
        batch(mask, groups, routed, normalizer=4)
    with pytest.raises(ValueError, match=r"psd_loss: token_div \(3, 4\) differs from the batch's answer mask \(3, 3\)"):
        psd_loss(div, batch(mask[:, :3], groups, routed))
    with pytest.raises(ValueError, match=r"shape \[B=3\]"):
        batch(mask, groups[:2], routed)
    with pytest.raises(ValueError, match=r"5 routed answer tokens but teacher_ids \(4, 2\)"):
        PSDBatch(mask, routed, groups, 5, torch.zeros(4, 2, dtype=torch.long), torch.zeros(4, 2))


def test_psd_batch_of_responses_pads_masks_and_gathers_routed_teacher_rows():
    """Per-response masks of different lengths, teacher rows only for the routed responses."""
    masks = [torch.tensor([0, 1, 1]), torch.tensor([1, 1]), torch.tensor([1, 0, 0, 1])]
    top = [(torch.full((2, 2), i), torch.full((2, 2), -float(i))) for i in (1, 2)]
    b = PSDBatch.of_responses(masks, [True, True, False], [0, 0, 1], 4, teacher=[*top, None], top_k=2)
    assert b.mask.tolist() == [[False, True, True, False], [True, True, False, False], [False] * 4]
    assert b.tokens == 4 and b.any_routed and b.teacher_ids[:, 0].tolist() == [1, 1, 2, 2]
    empty = PSDBatch.of_responses(masks, [False] * 3, [0, 0, 1], 0, width=5, teacher=[None] * 3, top_k=2)
    assert empty.mask.shape == (3, 5) and empty.tokens == 0 and not empty.any_routed
    assert tuple(empty.teacher_ids.shape) == (0, 2)
