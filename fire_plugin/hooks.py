"""The three hook protocols a host trainer calls, their FIRE-VLA implementations, and registries.

A host (our recipe, verl, any GRPO loop) composes FIRE-VLA from three injection points:

1. reward hook      responses + ground truth -> scalar rewards and validity (Eq. 1);
2. advantage hook   group rewards -> GRPO advantages (Eq. 2) and the training route (Eq. 3-4);
3. actor-loss term  GRPO policy loss + the routed PSD term (Eq. 6-8).

Each kind has a registry of factories, so config selects implementations by name
(``task.reward=trajectory``, ``algorithm.advantage=fire_grpo``, ``algorithm.loss_terms=[psd]``).
Advantage and loss-term factories take one argument, the :class:`~fire_plugin.settings.FireSettings`
(the config's knobs under their config names); reward factories take the score function's name.
Another task registers its own reward and keeps the rest.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from .groups import GroupStats, group_stats, grpo_advantages
from .losses import hybrid_loss
from .psd import PSDBatch, capped_jsd, compact_from_topk, psd_loss
from .registry import Registry
from .reward import REWARDS
from .router import route_groups
from .settings import PAPER, FireSettings

# ---- 1. reward --------------------------------------------------------------------------------


@dataclass
class RewardOutput:
    scores: torch.Tensor  # [B] float
    valid: torch.Tensor  # [B] bool: format-valid answers
    extras: dict[str, list] = field(default_factory=dict)  # per-response extra fields (e.g. l2)


class RewardHook(Protocol):
    def __call__(
        self,
        responses: Sequence[str],
        ground_truths: Sequence[Any],
        data_sources: Sequence[str] | None = None,
        extra_infos: Sequence[dict] | None = None,
    ) -> RewardOutput: ...


class ScoreFunctionReward:
    """Batch reward hook over a verl-style ``compute_score`` registered in ``REWARDS``."""

    def __init__(self, name: str = "trajectory"):
        self.name = name
        self.score_fn: Callable[..., dict] = REWARDS.get(name)

    def __call__(self, responses, ground_truths, data_sources=None, extra_infos=None) -> RewardOutput:
        if len(responses) != len(ground_truths):
            raise ValueError(f"reward hook: {len(responses)} responses but {len(ground_truths)} ground truths")
        n = len(responses)
        data_sources = data_sources or [self.name] * n
        extra_infos = extra_infos or [None] * n
        outs = [
            self.score_fn(ds, text, gt, info)
            for ds, text, gt, info in zip(data_sources, responses, ground_truths, extra_infos)
        ]
        extras = {k: [o[k] for o in outs] for k in outs[0] if k not in ("score", "valid")} if outs else {}
        return RewardOutput(
            scores=torch.tensor([float(o["score"]) for o in outs], dtype=torch.float64),
            valid=torch.tensor([bool(o["valid"]) for o in outs], dtype=torch.bool),
            extras=extras,
        )


# ---- 2. advantage stage ----------------------------------------------------------------------


@dataclass
class AdvantageOutput:
    advantages: torch.Tensor  # [N, G]
    routed: torch.Tensor  # [N] bool: z_i^train (all False for plain GRPO)
    stats: GroupStats


class AdvantageHook(Protocol):
    def __call__(self, rewards: torch.Tensor, valid: torch.Tensor, seed: int | None = None) -> AdvantageOutput: ...


class GRPOAdvantage:
    """Standard GRPO (Eq. 2); routes nothing. Reads ``settings.adv_eps``."""

    def __init__(self, settings: FireSettings = PAPER):
        self.settings = settings

    def __call__(self, rewards, valid, seed: int | None = None) -> AdvantageOutput:
        stats = group_stats(rewards, valid)
        adv = grpo_advantages(rewards, eps=self.settings.adv_eps)
        return AdvantageOutput(adv, torch.zeros(len(stats), dtype=torch.bool), stats)


class FireAdvantage(GRPOAdvantage):
    """GRPO advantages for every group plus the batch-relative route of Eq. 4.

    Call it on the WHOLE global batch (all prompt groups of one update, gathered across
    ranks): the percentiles are batch statistics, never per device or micro-batch.
    Reads ``settings.adv_eps``, ``route`` (Eq. 4 or a control, :func:`route_groups`),
    ``route_quantile`` and ``route_min_valid``; ``seed`` (one per update) fixes ``route=random``'s draw.
    """

    def __call__(self, rewards, valid, seed: int | None = None) -> AdvantageOutput:
        out = super().__call__(rewards, valid)
        s = self.settings
        out.routed = route_groups(out.stats, s.route, quantile=s.route_quantile, min_valid=s.route_min_valid, seed=seed)
        return out


# ---- 3. actor-loss term ----------------------------------------------------------------------


class ActorLossTerm(Protocol):
    def __call__(
        self, policy_loss: torch.Tensor, answer_logits: torch.Tensor, batch: PSDBatch
    ) -> tuple[torch.Tensor, dict]: ...


class PSDLossTerm:
    """Routed privileged self-distillation added to the GRPO loss (Eq. 6-8).

    ``answer_logits [n, V]``: the student's temperature-1 logits at ``batch.mask`` (the routed
    answer tokens of this micro-batch), in row-major order; ``batch`` (:class:`~fire_plugin.psd.PSDBatch`)
    carries the teacher's top-k at exactly those tokens and D_B. Reads ``settings.psd_lambda``,
    ``jsd_beta`` and ``jsd_cap``.
    """

    def __init__(self, settings: FireSettings = PAPER):
        self.settings = settings

    def __call__(self, policy_loss, answer_logits, batch: PSDBatch) -> tuple[torch.Tensor, dict]:
        if batch.teacher_ids is None:
            raise ValueError("PSD term: the batch carries no teacher top-k (PSDBatch.teacher_ids)")
        if answer_logits.shape[0] != batch.tokens:
            raise ValueError(f"PSD term: {batch.tokens} routed answer tokens but {answer_logits.shape[0]} student rows")
        token_div = answer_logits.new_zeros(batch.mask.shape)
        if batch.tokens:
            div = self.token_divergence(answer_logits, batch.teacher_ids, batch.teacher_logprobs)
            token_div = token_div.masked_scatter(batch.mask.to(token_div.device), div.to(token_div.dtype))
        else:
            # keep the student graph attached so every rank runs the same backward
            token_div = token_div + answer_logits.sum() * 0.0
        return self.aggregate(policy_loss, token_div, batch)

    def token_divergence(
        self, answer_logits: torch.Tensor, teacher_ids: torch.Tensor, teacher_logprobs: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 6 per token: capped JSD ``[n]`` between the student rows and the teacher's top-k."""
        p_s, p_t = compact_from_topk(answer_logits, teacher_ids, teacher_logprobs)
        return capped_jsd(p_s, p_t, beta=self.settings.jsd_beta, cap=self.settings.jsd_cap)

    def aggregate(
        self, policy_loss: torch.Tensor, token_div: torch.Tensor, batch: PSDBatch, scale: float = 1.0
    ) -> tuple[torch.Tensor, dict]:
        """Eq. 7-8 from per-token divergences ``token_div [B, T]`` (zero off ``batch.mask``).

        ``scale`` multiplies the PSD term before Eq. 8; a host whose optimiser averages
        gradients over DP ranks passes the DP size so the sum over ranks stays Eq. 7.
        """
        psd = psd_loss(token_div, batch)
        loss = hybrid_loss(policy_loss, psd * scale, lam=self.settings.psd_lambda, any_routed=batch.any_routed)
        mask = batch.mask.to(token_div.device)
        capped = float((token_div.detach()[mask] >= self.settings.jsd_cap).float().mean()) if batch.tokens else 0.0
        return loss, {"psd_loss": float(psd.detach()), "psd_tokens": batch.tokens, "psd_capped_fraction": capped}


# ---- registries --------------------------------------------------------------------------------

REWARD_HOOKS: Registry[Callable[..., RewardHook]] = Registry("reward hook")
ADVANTAGES: Registry[Callable[..., AdvantageHook]] = Registry("advantage estimator")
LOSS_TERMS: Registry[Callable[..., ActorLossTerm]] = Registry("actor-loss term")

REWARD_HOOKS.register("score_function", ScoreFunctionReward)
ADVANTAGES.register("grpo", GRPOAdvantage)
ADVANTAGES.register("fire_grpo", FireAdvantage)
LOSS_TERMS.register("psd", PSDLossTerm)
