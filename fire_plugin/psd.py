"""Privileged self-distillation: compact top-k + residual distributions, the capped token
JSD (paper Eq. 6) and its answer-token-weighted aggregation (Eq. 7).

Conventions (docs/design.md, "Conventions"): the teacher's top-k ids by logit, ties to the lower id; both sides'
probabilities come from their own full-vocabulary softmax at temperature 1, gathered at
those ids; the residual bucket is ``1 - sum`` computed in log space and clamped at 0, never
renormalised. Gradients reach the student only; the teacher side is detached.

Streaming form: the teacher worker runs :func:`teacher_topk` and ships ``(ids, logprobs)``
per token; the actor calls :func:`compact_from_topk`, so no full-vocabulary teacher tensor is
kept beyond one teacher micro-batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from .settings import PAPER

_LOW_PRECISION = (torch.float16, torch.bfloat16)


def _log_softmax(logits: torch.Tensor) -> torch.Tensor:
    """Full-vocabulary log-probabilities at temperature 1, in at least float32."""
    if logits.dtype in _LOW_PRECISION:
        logits = logits.float()
    return torch.log_softmax(logits, dim=-1)


def _residual(top_logp: torch.Tensor) -> torch.Tensor:
    """Probability outside the top-k: ``1 - exp(logsumexp(top_logp))`` via ``-expm1``, clamped at 0.

    ``-expm1(x)`` is accurate when the top-k mass ``exp(x)`` is close to 1, where a plain
    ``1 - sum`` cancels; its gradient ``-exp(x)`` stays finite (``log1p(-exp(x))`` would not).
    """
    top_mass_log = torch.logsumexp(top_logp, dim=-1, keepdim=True).clamp(max=0.0)
    return -torch.expm1(top_mass_log)


def _top_ids_lower_first(logits: torch.Tensor, k: int) -> torch.Tensor:
    """Ids of the k largest logits ordered by (-logit, id): ties go to the lower id.

    ``torch.topk`` gives the right k-th value but an arbitrary choice among tied ids, so we
    take every id above the k-th value plus the lowest tied ids, then order them stably.
    """
    kth = torch.topk(logits, k, dim=-1).values[..., -1:]
    above = logits > kth
    tied = logits == kth
    room = k - above.sum(dim=-1, keepdim=True)
    take = above | (tied & (tied.cumsum(dim=-1) <= room))
    vocab_ids = torch.arange(logits.shape[-1], device=logits.device).expand_as(logits)
    ids = vocab_ids[take].view(*logits.shape[:-1], k)  # row-major: ascending ids per row
    order = torch.sort(logits.gather(-1, ids), dim=-1, descending=True, stable=True).indices
    return ids.gather(-1, order)


def teacher_topk(teacher_logits: torch.Tensor, top_k: int = PAPER.top_k) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher side, run on the teacher worker: ``(ids[..., k] long, logprobs[..., k])``.

    ``logprobs`` are the teacher's full-vocabulary log-softmax (temperature 1) at its top-k ids,
    ordered by decreasing logit with ties to the lower id. No gradient: the teacher is frozen.
    """
    if teacher_logits.ndim < 1:
        raise ValueError("teacher_logits: expected shape [..., V]")
    vocab = teacher_logits.shape[-1]
    if isinstance(top_k, bool) or not isinstance(top_k, int) or not 1 <= top_k <= vocab:
        raise ValueError(f"top_k: expected an integer in [1, V={vocab}], got {top_k!r}")
    with torch.no_grad():
        logits = teacher_logits.detach()
        if bool(torch.isnan(logits).any()):
            raise ValueError("teacher_logits: contains NaN")
        ids = _top_ids_lower_first(logits, top_k)
        logprobs = _log_softmax(logits).gather(-1, ids)
    return ids, logprobs


def compact_from_topk(
    student_logits: torch.Tensor, teacher_ids: torch.Tensor, teacher_logprobs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Compact ``(P_S, P_T)``, each ``[..., k+1]``: k teacher-top-k bins + one residual bucket.

    ``P_S`` carries the student's gradient; ``P_T`` is detached. Neither is renormalised.
    """
    lead, vocab = tuple(student_logits.shape[:-1]), student_logits.shape[-1]
    if tuple(teacher_ids.shape[:-1]) != lead or tuple(teacher_logprobs.shape) != tuple(teacher_ids.shape):
        raise ValueError(
            f"compact_from_topk: student_logits {tuple(student_logits.shape)}, teacher_ids "
            f"{tuple(teacher_ids.shape)} and teacher_logprobs {tuple(teacher_logprobs.shape)} "
            "must share leading dims; ids and logprobs must have equal shape"
        )
    if teacher_ids.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"teacher_ids: expected an integer tensor, got {teacher_ids.dtype}")
    if teacher_ids.numel() and (int(teacher_ids.min()) < 0 or int(teacher_ids.max()) >= vocab):
        raise ValueError(f"teacher_ids: ids must lie in [0, V={vocab})")
    student_top = _log_softmax(student_logits).gather(-1, teacher_ids.long())
    teacher_top = teacher_logprobs.detach().to(student_top.dtype)
    p_s = torch.cat([student_top.exp(), _residual(student_top)], dim=-1)
    p_t = torch.cat([teacher_top.exp(), _residual(teacher_top)], dim=-1)
    return p_s, p_t


def compact_distributions(
    student_logits: torch.Tensor, teacher_logits: torch.Tensor, top_k: int = PAPER.top_k
) -> tuple[torch.Tensor, torch.Tensor]:
    """Compact ``(P_S, P_T)`` over the teacher's top-k tokens + 1 residual bucket (Sec. 3.4).

    Equal to ``compact_from_topk(student_logits, *teacher_topk(teacher_logits, top_k))``.
    """
    if tuple(student_logits.shape) != tuple(teacher_logits.shape):
        raise ValueError(
            f"compact_distributions: student_logits {tuple(student_logits.shape)} and "
            f"teacher_logits {tuple(teacher_logits.shape)} differ in shape"
        )
    return compact_from_topk(student_logits, *teacher_topk(teacher_logits, top_k))


def _kl_to_mixture(p: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``sum_j p_j log(p_j / m_j)`` with ``0 log 0 = 0``; masked so zero bins give finite gradients."""
    present = p > 0
    safe_p = torch.where(present, p, torch.ones_like(p))
    # p > 0 implies m >= beta p > 0 for 0 < beta < 1; the floor only guards subnormal underflow
    safe_m = torch.where(present, m.clamp_min(torch.finfo(m.dtype).tiny), torch.ones_like(m))
    terms = torch.where(present, p * (safe_p.log() - safe_m.log()), torch.zeros_like(p))
    return terms.sum(dim=-1)


def capped_jsd(
    p_s: torch.Tensor, p_t: torch.Tensor, beta: float = PAPER.jsd_beta, cap: float = PAPER.jsd_cap
) -> torch.Tensor:
    """Eq. 6: ``J = beta KL(P_S||M) + (1-beta) KL(P_T||M)``, ``M = beta P_S + (1-beta) P_T``; ``min(J, cap)``.

    Natural log (nats; ``J <= ln 2`` at beta = 0.5). Returns ``[...]`` (the last dim reduced).
    Tokens with ``J > cap`` get exactly zero gradient (``clamp``).
    """
    if tuple(p_s.shape) != tuple(p_t.shape) or p_s.ndim < 1:
        raise ValueError(
            f"capped_jsd: P_S {tuple(p_s.shape)} and P_T {tuple(p_t.shape)} must have equal shape [..., K]"
        )
    if not 0.0 < beta < 1.0:
        raise ValueError(f"beta: expected a number in (0, 1), got {beta}")
    if not cap > 0:
        raise ValueError(f"cap: expected a positive number (inf disables the cap), got {cap}")
    p_t = p_t.detach()
    m = beta * p_s + (1.0 - beta) * p_t
    jsd = beta * _kl_to_mixture(p_s, m) + (1.0 - beta) * _kl_to_mixture(p_t, m)
    return jsd.clamp(max=cap)


def routed_answer_tokens(answer_masks: Sequence[torch.Tensor], routed: Sequence[bool]) -> int:
    """D_B (Eq. 7): the answer tokens of routed responses, summed over the given responses. Count it
    over one actor minibatch (every rank and micro-batch) and hand it to each :class:`PSDBatch`,
    so the micro-batch losses add up to the minibatch's Eq. 7. Both hosts count D_B here."""
    if len(answer_masks) != len(routed):
        raise ValueError(f"routed_answer_tokens: {len(answer_masks)} answer masks but {len(routed)} route flags")
    return int(sum(int(mask.bool().sum()) for mask, z in zip(answer_masks, routed) if bool(z)))


@dataclass(frozen=True)
class PSDBatch:
    """One micro-batch's inputs to the PSD term (Eq. 6-7), checked once when it is built.

    ``answer_mask [B, T]`` bool: the answer tokens of each response (padding False); ``routed [B]``
    bool: z_i broadcast to its group's responses (checked constant per ``group_ids [B]``);
    ``normalizer``: D_B of the whole actor minibatch (:func:`routed_answer_tokens`);
    ``teacher_ids`` / ``teacher_logprobs [n, k]``: the teacher's top-k at the n routed answer tokens
    in row-major order, or None where the host computes the divergence in its own logits pass
    (verl's). ``mask`` (the routed answer tokens) and ``tokens`` (n) are derived here, once.
    Build it with :meth:`of_responses` from per-response masks.
    """

    answer_mask: torch.Tensor
    routed: torch.Tensor
    group_ids: torch.Tensor
    normalizer: float
    teacher_ids: torch.Tensor | None = None
    teacher_logprobs: torch.Tensor | None = None
    mask: torch.Tensor = field(init=False, repr=False)
    tokens: int = field(init=False)

    def __post_init__(self):
        answer, batch = self.answer_mask, self.answer_mask.shape[0] if self.answer_mask.ndim else 0
        if answer.ndim != 2:
            raise ValueError(f"PSDBatch: answer_mask: expected shape [B, T], got {tuple(answer.shape)}")
        if tuple(self.routed.shape) != (batch,) or tuple(self.group_ids.shape) != (batch,):
            raise ValueError(
                f"PSDBatch: routed {tuple(self.routed.shape)} and group_ids "
                f"{tuple(self.group_ids.shape)} must have shape [B={batch}]"
            )
        routed = self.routed.to(answer.device).bool()
        groups = self.group_ids.to(answer.device)
        for gid in torch.unique(groups):
            members = routed[groups == gid]
            if bool(members.any()) != bool(members.all()):
                raise ValueError(
                    f"PSDBatch: routed: responses of group {gid.item()} disagree; z_i is one flag per group"
                )
        mask = answer.bool() & routed[:, None]
        tokens = int(mask.sum())
        if self.normalizer < tokens or (self.normalizer == 0 and tokens > 0):
            raise ValueError(
                f"PSDBatch: normalizer {self.normalizer} is smaller than this micro-batch's "
                f"{tokens} routed answer tokens"
            )
        if (self.teacher_ids is None) != (self.teacher_logprobs is None):
            raise ValueError("PSDBatch: teacher_ids and teacher_logprobs come together")
        if self.teacher_ids is not None and (
            self.teacher_ids.shape[0] != tokens or self.teacher_logprobs.shape != self.teacher_ids.shape
        ):
            raise ValueError(
                f"PSDBatch: {tokens} routed answer tokens but teacher_ids "
                f"{tuple(self.teacher_ids.shape)} and teacher_logprobs "
                f"{tuple(self.teacher_logprobs.shape)} (expected [{tokens}, k] each)"
            )
        object.__setattr__(self, "routed", routed)
        object.__setattr__(self, "group_ids", groups)
        object.__setattr__(self, "normalizer", float(self.normalizer))
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "tokens", tokens)

    @property
    def any_routed(self) -> bool:
        """z_B of Eq. 8: the minibatch has routed answer tokens (D_B > 0)."""
        return self.normalizer > 0

    @classmethod
    def of_responses(
        cls,
        answer_masks: Sequence[torch.Tensor],
        routed: Sequence[bool],
        group_ids: Sequence[int] | torch.Tensor,
        normalizer: float,
        width: int | None = None,
        teacher: Sequence[tuple[torch.Tensor, torch.Tensor] | None] | None = None,
        top_k: int = PAPER.top_k,
        device: torch.device | str | None = None,
    ) -> PSDBatch:
        """From per-response answer masks ``[R_i]`` (padded here to ``width``, default the longest)
        and, when the host ships them, each routed response's teacher top-k ``(ids, logprobs)``
        ``[answer tokens, k]`` (None for an unrouted response or one without answer tokens)."""
        width = max((int(m.shape[0]) for m in answer_masks), default=0) if width is None else width
        answer = torch.zeros((len(answer_masks), width), dtype=torch.bool, device=device)
        for i, m in enumerate(answer_masks):
            if m.shape[0] > width:
                raise ValueError(f"PSDBatch: response {i} has {m.shape[0]} mask entries for width {width}")
            answer[i, : m.shape[0]] = m.to(answer.device).bool()
        ids = logprobs = None
        if teacher is not None:
            rows = [t for t, z in zip(teacher, routed) if z and t is not None]
            ids = (
                torch.cat([r[0] for r in rows]).to(answer.device)
                if rows
                else torch.zeros((0, top_k), dtype=torch.long, device=answer.device)
            )
            logprobs = (
                torch.cat([r[1] for r in rows]).to(answer.device)
                if rows
                else torch.zeros((0, top_k), device=answer.device)
            )
        return cls(
            answer,
            torch.as_tensor(list(routed), dtype=torch.bool, device=answer.device),
            torch.as_tensor(group_ids, device=answer.device),
            normalizer,
            ids,
            logprobs,
        )


def psd_loss(token_div: torch.Tensor, batch: PSDBatch) -> torch.Tensor:
    """Eq. 7: answer-token-weighted mean of the capped token divergence over routed responses.

    Eq. 7 nests per-response and per-group means, ``l_ig = N_ig^-1 sum_t m d`` and
    ``l_i = N_i^-1 sum_g N_ig l_ig``, but the weights cancel:
    ``sum_i z_i N_i l_i = sum_i z_i sum_g sum_t m_igt d_igt``. So the loss is the plain sum
    of ``m * d`` over routed responses divided by ``D_B`` = number of routed answer tokens;
    long answers weigh more, responses are NOT averaged first.

    ``token_div [B, T]`` on ``batch.mask``; ``batch.normalizer`` is D_B over the whole actor
    minibatch, so micro-batch losses sum to the minibatch loss. With ``D_B == 0`` the result is an
    exact 0 that stays in the autograd graph, so every FSDP rank runs the same backward.
    """
    if tuple(token_div.shape) != tuple(batch.mask.shape):
        raise ValueError(
            f"psd_loss: token_div {tuple(token_div.shape)} differs from the batch's answer mask "
            f"{tuple(batch.mask.shape)}"
        )
    weights = batch.mask.to(token_div.device)
    # where, not multiply: padding positions may hold non-finite values and must not leak in
    summed = torch.where(weights, token_div, torch.zeros_like(token_div)).sum()
    if batch.normalizer == 0:
        return summed * 0.0
    return summed / batch.normalizer
