"""Unresolved-failure routing: the batch-relative training gate (paper Eq. 4) and the
frozen evaluation-time persistent-failure detector (Sec. 3.2, App. C).

Both use numpy's default (linear) percentile and ``<=`` comparisons (docs/design.md,
"Conventions"). They differ in which groups the percentiles are taken over:

* the training route uses ALL N groups of the global batch (validity is only the third
  condition of Eq. 4), gathered across ranks by the caller before routing;
* the frozen detector is calibrated once among groups with valid fraction >= min_valid,
  then its thresholds never change.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass

import numpy as np
import torch

from .groups import GroupStats
from .settings import PAPER, ROUTES

#: The paper's frozen thresholds (Sec. 3.2 and App. C), calibrated on the SFT G=4 split.
PAPER_MEAN_MAX = 0.4457839238
PAPER_STD_MAX = 0.0747977498
PAPER_MIN_VALID = PAPER.route_min_valid


def _check_stats(stats: GroupStats, where: str) -> None:
    if not isinstance(stats, GroupStats):
        raise ValueError(f"{where}: expected GroupStats (see groups.group_stats), got {type(stats).__name__}")


def _check_fraction(value: float, name: str) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}: expected a number in [0, 1], got {value}")
    return value


def _percentile(values: torch.Tensor, quantile: float) -> float:
    """numpy's default linear quantile of a 1-D tensor, in float64."""
    return float(np.quantile(values.detach().cpu().to(torch.float64).numpy(), quantile))


def _gate(stats: GroupStats, mean_max: float, std_max: float, min_valid: float) -> torch.Tensor:
    """``mean <= mean_max & std <= std_max & valid_frac >= min_valid`` as a BoolTensor [N]."""
    return (stats.mean <= mean_max) & (stats.std <= std_max) & (stats.valid_frac >= min_valid)


def route_unresolved(
    stats: GroupStats, quantile: float = PAPER.route_quantile, min_valid: float = PAPER.route_min_valid
) -> torch.Tensor:
    """Eq. 4: ``z_i = 1[mean_i <= Q_q(mean) & std_i <= Q_q(std) & v_i >= min_valid]``.

    ``Q_q`` is numpy's linear quantile over ALL N groups of the batch, low-validity groups
    included: they shift the percentiles but are never routed themselves.
    Returns a BoolTensor [N] on the stats' device.
    """
    _check_stats(stats, "route_unresolved")
    quantile = _check_fraction(quantile, "quantile")
    min_valid = _check_fraction(min_valid, "min_valid")
    if len(stats) == 0:
        raise ValueError("route_unresolved: the batch has no groups")
    mean_q = _percentile(stats.mean, quantile)
    std_q = _percentile(stats.std, quantile)
    return _gate(stats, mean_q, std_q, min_valid)


def route_groups(
    stats: GroupStats,
    route: str = PAPER.route,
    quantile: float = PAPER.route_quantile,
    min_valid: float = PAPER.route_min_valid,
    seed: int | None = None,
) -> torch.Tensor:
    """The groups that get PSD under ``route`` (``settings.ROUTES``), a BoolTensor [N]:

    * ``unresolved``: Eq. 4 (:func:`route_unresolved`), the paper's gate;
    * ``valid``: every group with ``valid_frac >= min_valid`` (Eq. 4's third condition alone);
    * ``random``: as many groups as Eq. 4 routes in this batch, drawn uniformly without replacement
      among those valid ones (``seed``, required, fixes the draw: the host passes one per update,
      so a resumed run draws what an uninterrupted one would).

    The two controls keep Eq. 4's validity condition, so every routed group still has answer
    tokens for PSD; they change only which of those groups are chosen.
    """
    if route not in ROUTES:
        raise ValueError(f"route: expected one of {', '.join(ROUTES)}, got {route!r}")
    gate = route_unresolved(stats, quantile=quantile, min_valid=min_valid)
    if route == "unresolved":
        return gate
    eligible = stats.valid_frac >= _check_fraction(min_valid, "min_valid")
    if route == "valid":
        return eligible
    if seed is None:
        raise ValueError("route_groups: route='random' needs a seed (one per update)")
    candidates = eligible.nonzero().flatten().cpu()
    draw = torch.randperm(len(candidates), generator=torch.Generator().manual_seed(int(seed)))
    chosen = candidates[draw[: int(gate.sum())]]
    out = torch.zeros_like(gate)
    out[chosen.to(out.device)] = True
    return out


@dataclass(frozen=True)
class FrozenDetector:
    """Evaluation-time persistent-failure detector with fixed thresholds.

    ``detector(stats)`` marks groups with ``mean <= mean_max``, ``std <= std_max`` and
    ``valid_frac >= min_valid``. It measures every checkpoint on one scale and never routes
    training.
    """

    mean_max: float
    std_max: float
    min_valid: float = PAPER_MIN_VALID

    def __post_init__(self):
        for name in ("mean_max", "std_max", "min_valid"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"FrozenDetector.{name}: expected a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        _check_fraction(self.min_valid, "FrozenDetector.min_valid")

    @classmethod
    def paper(cls) -> FrozenDetector:
        """The thresholds frozen in the paper: 0.4457839238, 0.0747977498, 0.5."""
        return cls(PAPER_MEAN_MAX, PAPER_STD_MAX, PAPER_MIN_VALID)

    @classmethod
    def calibrate(
        cls, stats: GroupStats, quantile: float = PAPER.route_quantile, min_valid: float = PAPER.route_min_valid
    ) -> FrozenDetector:
        """Thresholds = linear ``quantile`` of mean and of std among groups with valid_frac >= min_valid.

        Unlike the training route, low-validity groups do not enter the percentiles.
        """
        _check_stats(stats, "FrozenDetector.calibrate")
        quantile = _check_fraction(quantile, "quantile")
        min_valid = _check_fraction(min_valid, "min_valid")
        eligible = stats.valid_frac >= min_valid
        if not bool(eligible.any()):
            raise ValueError(
                f"FrozenDetector.calibrate: no group has valid_frac >= {min_valid} (out of {len(stats)} groups)"
            )
        return cls(_percentile(stats.mean[eligible], quantile), _percentile(stats.std[eligible], quantile), min_valid)

    def __call__(self, stats: GroupStats) -> torch.Tensor:
        """BoolTensor [N]: the groups this detector marks as persistent failures."""
        _check_stats(stats, "FrozenDetector")
        return _gate(stats, self.mean_max, self.std_max, self.min_valid)

    def to_dict(self) -> dict:
        return {"mean_max": self.mean_max, "std_max": self.std_max, "min_valid": self.min_valid}

    def save(self, path: str | os.PathLike) -> None:
        """Write the thresholds as JSON, atomically (tmp file, fsync, os.replace).

        ``json`` writes floats with ``repr``, the shortest text that reads back to the same
        double (up to 17 significant digits), so a load returns exactly these thresholds.
        """
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(prefix=".frozen_detector.", suffix=".tmp", dir=directory)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(self.to_dict(), fh, indent=2)
                fh.write("\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike) -> FrozenDetector:
        """Read thresholds written by :meth:`save` (keys mean_max, std_max, min_valid)."""
        path = os.fspath(path)
        try:
            with open(path, encoding="utf-8") as fh:
                data = json.load(fh)
        except json.JSONDecodeError as exc:
            raise ValueError(f"FrozenDetector.load: {path} is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ValueError(f"FrozenDetector.load: {path} must hold a JSON object")
        missing = [key for key in ("mean_max", "std_max", "min_valid") if key not in data]
        if missing:
            raise ValueError(f"FrozenDetector.load: {path} lacks {', '.join(missing)}")
        return cls(data["mean_max"], data["std_max"], data["min_valid"])
