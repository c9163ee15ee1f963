"""Actor losses: the PPO-clipped GRPO policy loss and the hybrid FIRE-VLA loss (paper Eq. 8).

Token-mean aggregation: one mean over all response tokens of the actor minibatch. With
micro-batches or several ranks, pass the minibatch's total response-token count as
``normalizer`` so that the micro-batch losses sum to the minibatch loss.
"""

from __future__ import annotations

import torch

from .settings import PAPER

# exp() of a log-ratio beyond this overflows float32 soon after; such tokens are far outside
# the clip range anyway, so bounding the log-ratio changes nothing but the overflow.
_MAX_LOG_RATIO = 20.0


def _check_same_shape(reference: torch.Tensor, **tensors: torch.Tensor) -> None:
    for name, tensor in tensors.items():
        if tuple(tensor.shape) != tuple(reference.shape):
            raise ValueError(f"{name}: shape {tuple(tensor.shape)} differs from logprobs {tuple(reference.shape)}")


def _masked_sum(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # where, not multiply: padded positions may hold non-finite values
    return torch.where(mask, values, torch.zeros_like(values)).sum()


def _checked_grpo_inputs(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    response_mask: torch.Tensor,
    clip_ratio: float,
    clip_ratio_high: float | None,
    kl_coef: float,
    ref_logprobs: torch.Tensor | None,
) -> tuple[torch.Tensor, float, float]:
    """:func:`grpo_policy_loss`'s argument checks; returns ``(advantages as [B, 1] or [B, T], low, high)``
    with the clip bounds as floats."""
    if logprobs.ndim != 2:
        raise ValueError(f"logprobs: expected shape [B, T], got {tuple(logprobs.shape)}")
    _check_same_shape(logprobs, old_logprobs=old_logprobs, response_mask=response_mask)
    if advantages.ndim == 1 and advantages.shape[0] == logprobs.shape[0]:
        advantages = advantages[:, None]
    elif tuple(advantages.shape) != tuple(logprobs.shape):
        raise ValueError(
            f"advantages: expected shape [B] or [B, T] = {tuple(logprobs.shape)}, got {tuple(advantages.shape)}"
        )
    low = float(clip_ratio)
    high = low if clip_ratio_high is None else float(clip_ratio_high)
    if not (0.0 <= low < 1.0 and high >= 0.0):
        raise ValueError(f"clip ratios: expected 0 <= clip_ratio < 1 and clip_ratio_high >= 0, got {low}, {high}")
    if kl_coef < 0:
        raise ValueError(f"kl_coef: expected >= 0, got {kl_coef}")
    if kl_coef > 0 and ref_logprobs is None:
        raise ValueError("ref_logprobs: required when kl_coef > 0")
    if ref_logprobs is not None:
        _check_same_shape(logprobs, ref_logprobs=ref_logprobs)
    return advantages, low, high


def grpo_policy_loss(
    logprobs: torch.Tensor,
    old_logprobs: torch.Tensor,
    advantages: torch.Tensor,
    response_mask: torch.Tensor,
    clip_ratio: float = 0.2,
    clip_ratio_high: float | None = None,
    kl_coef: float = 0.0,
    ref_logprobs: torch.Tensor | None = None,
    normalizer: int | float | torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict]:
    """Clipped GRPO surrogate, token-mean over response tokens; returns ``(loss, metrics)``.

    Per token, with ``r = exp(logprobs - old_logprobs)`` and the response's advantage A (Eq. 2):
    ``max(-A r, -A clip(r, 1 - clip_ratio, 1 + clip_ratio_high))`` (+ ``kl_coef * k3`` to the
    reference policy, ``k3 = exp(ref - logp) - (ref - logp) - 1``; off by default as in the
    paper). ``clip_ratio_high`` defaults to ``clip_ratio``. ``advantages``: [B] (one per
    response) or [B, T]. ``normalizer``: total response tokens of the minibatch (default: this
    call's count). Metrics (python floats over this call's response tokens): ``clip_fraction``
    (share of tokens where the clipped term is the active one), ``approx_kl`` (k3 estimate of
    KL(old || new)), ``ratio_mean``, ``response_tokens``, and ``ref_kl`` when a reference is given.
    """
    advantages, low, high = _checked_grpo_inputs(
        logprobs, old_logprobs, advantages, response_mask, clip_ratio, clip_ratio_high, kl_coef, ref_logprobs
    )

    mask = response_mask.bool()
    advantages = advantages.detach().to(logprobs.dtype)
    log_ratio = (logprobs - old_logprobs.detach()).clamp(-_MAX_LOG_RATIO, _MAX_LOG_RATIO)
    ratio = log_ratio.exp()
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - low, 1.0 + high)
    token_loss = torch.maximum(unclipped, clipped)
    ref_k3 = None
    if ref_logprobs is not None:
        to_ref = (ref_logprobs.detach() - logprobs).clamp(-_MAX_LOG_RATIO, _MAX_LOG_RATIO)
        ref_k3 = to_ref.exp() - to_ref - 1.0
        if kl_coef > 0:
            token_loss = token_loss + kl_coef * ref_k3

    local = int(mask.sum())
    total = local if normalizer is None else float(normalizer)
    if total < local or (total == 0 and local > 0):
        raise ValueError(f"normalizer: {total} is smaller than this micro-batch's {local} response tokens")
    summed = _masked_sum(token_loss, mask)
    loss = summed * 0.0 if total == 0 else summed / total

    with torch.no_grad():
        count = max(local, 1)
        metrics = {
            "clip_fraction": _masked_sum((clipped > unclipped).to(logprobs.dtype), mask).item() / count,
            "approx_kl": _masked_sum(ratio - 1.0 - log_ratio, mask).item() / count,
            "ratio_mean": _masked_sum(ratio, mask).item() / count,
            "response_tokens": float(local),
        }
        if ref_k3 is not None:
            metrics["ref_kl"] = _masked_sum(ref_k3, mask).item() / count
    return loss, metrics


def hybrid_loss(
    grpo_loss: torch.Tensor,
    psd_loss: torch.Tensor,
    lam: float = PAPER.psd_lambda,
    any_routed: bool | torch.Tensor = True,
) -> torch.Tensor:
    """Eq. 8: ``L = L_GRPO + lam * z_B * L_PSD`` with ``z_B = 1[D_B > 0]`` (``any_routed``).

    ``any_routed`` should be the minibatch-wide flag (D_B summed over ranks and micro-batches).
    When it is false the PSD term is multiplied by 0 rather than dropped, so its graph (and
    every FSDP rank's backward) stays the same.
    """
    if lam < 0:
        raise ValueError(f"lam: expected >= 0, got {lam}")
    gate = 1.0 if bool(any_routed) else 0.0
    return grpo_loss + (lam * gate) * psd_loss
