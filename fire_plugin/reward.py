"""Trajectory reward (paper Eq. 1) and verl's custom-reward entry point."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .registry import Registry
from .trajectory import parse_waypoints

#: Reward functions by name, each with verl's ``compute_score`` signature. Another task
#: registers its own (e.g. a 3-D reaching reward) and selects it by name in config.
REWARDS: Registry[Callable[..., dict]] = Registry("reward")


def as_waypoints(
    value: Any, name: str = "ground_truth", num_points: int | None = None, dim: int | None = None
) -> np.ndarray:
    """Array ``[num_points, dim]`` from a list/array/JSON string, or one clear ValueError."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{name}: not a JSON list of waypoints ({exc})") from None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot be read as a waypoint array ({exc})") from None
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected shape [num_points, dim], got {arr.shape}")
    if num_points is not None and arr.shape[0] != num_points:
        raise ValueError(f"{name}: expected {num_points} waypoints, got {arr.shape[0]}")
    if dim is not None and arr.shape[1] != dim:
        raise ValueError(f"{name}: expected waypoints of dimension {dim}, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: waypoints contain non-finite values")
    return arr


def trajectory_reward(pred: np.ndarray | None, gt: np.ndarray) -> float:
    """Eq. 1: ``r = 1 / (1 + (1/T) sum_t ||p_t - p*_t||_2^2)``; ``0.0`` for an invalid answer.

    The mean is over the T waypoints of the squared Euclidean distance (not over the
    2T coordinates). ``pred=None`` is an invalid response and gets reward 0 (Sec. 3.1), and so
    does a prediction whose error is not finite (non-finite values, or a squared error that
    overflows).
    """
    gt = as_waypoints(gt, "gt")
    if pred is None:
        return 0.0
    pred = np.asarray(pred, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"trajectory_reward: pred shape {pred.shape} != gt shape {gt.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        msd = float(np.mean(np.sum((pred - gt) ** 2, axis=-1)))
    return 1.0 / (1.0 + msd) if math.isfinite(msd) else 0.0


def answer_l2(pred: np.ndarray | None, gt: np.ndarray) -> float:
    """Mean per-waypoint Euclidean error of an answer; nan for ``None`` or an error that overflows."""
    if pred is None:
        return math.nan
    with np.errstate(over="ignore", invalid="ignore"):
        l2 = float(np.mean(np.linalg.norm(np.asarray(pred, dtype=np.float64) - gt, axis=-1)))
    return l2 if math.isfinite(l2) else math.nan


def compute_score(
    data_source: str, solution_str: str, ground_truth: Any, extra_info: dict | None = None, **kwargs
) -> dict:
    """verl custom-reward signature: ``{"score": r, "valid": bool, "l2": Avg L2 or nan}``.

    ``ground_truth`` is the future trajectory (list, array or JSON string). The number of
    waypoints and their dimension come from it, so the same function scores any task with
    the same answer format. ``l2`` is the mean per-waypoint Euclidean error of a valid answer;
    an answer whose error is not finite is invalid.
    """
    gt = as_waypoints(ground_truth)
    pred = parse_waypoints(solution_str, num_points=gt.shape[0], dim=gt.shape[1])
    l2 = answer_l2(pred, gt)
    if math.isnan(l2):
        pred = None
    return {"score": trajectory_reward(pred, gt), "valid": pred is not None, "l2": l2}


REWARDS.register("trajectory", compute_score)
