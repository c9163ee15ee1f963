"""What changes with the step, written once: the learning-rate factor and the sampling seeds.

Every process derives its sampling seed with :func:`derive_seed` (nanoGPT's one line per
process): rollouts, SFT's validity check, vLLM requests, round jobs and evaluation (whose batch
index is the step and whose mode is a parallel stream, so its seeds depend on seed, batch and mode
only). Both the RL actor and SFT use :func:`lr_lambda`.
"""

from __future__ import annotations

import math

#: Seed strides: one update step, one actor rank. Primes, so the seeds of nearby (step, rank,
#: offset) triples do not coincide at the sizes used here.
STEP_STRIDE, RANK_STRIDE = 100_003, 7919


def derive_seed(base: int, *, step: int = 0, rank: int = 0, offset: int = 0) -> int:
    """``base + 100_003 * step + 7919 * rank + offset``: the seed of one update's rollout
    (``step``), on one actor rank or other parallel stream (``rank``), for the chunk or request
    starting at ``offset``."""
    return base + STEP_STRIDE * step + RANK_STRIDE * rank + offset


def lr_lambda(total_steps: int, warmup_ratio: float, schedule: str):
    """Linear warm-up over ``ceil(warmup_ratio * total)`` steps, then constant or cosine."""
    warmup = max(1, math.ceil(warmup_ratio * total_steps)) if warmup_ratio > 0 else 0
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"optim.schedule: expected 'constant' or 'cosine', got {schedule!r}")

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if schedule == "constant" or total_steps <= warmup:
            return 1.0
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / (total_steps - warmup))))

    return factor


def num_updates(trainer, num_samples: int) -> int:
    """The job's update count: ``trainer.updates``, or 0 for one epoch; more than one epoch's
    worth is refused (the entry calls this as soon as the data is read, before SFT or any worker)."""
    if trainer.updates * trainer.prompts_per_update > num_samples:
        raise ValueError(
            f"trainer.updates={trainer.updates} x trainer.prompts_per_update="
            f"{trainer.prompts_per_update} exceeds the {num_samples} prompts of this job "
            "(one epoch without replacement)"
        )
    if num_samples < trainer.prompts_per_update:
        raise ValueError(
            f"trainer.prompts_per_update={trainer.prompts_per_update} exceeds the {num_samples} prompts of this job"
        )
    return trainer.updates or num_samples // trainer.prompts_per_update
