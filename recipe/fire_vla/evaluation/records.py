"""Evaluation records read back: the per-sample JSONL that :mod:`.evaluate` writes, as arrays
for the metrics (``load_eval_records``), with one clear error per unreadable line."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fire_plugin.metrics import MethodRecords, apply_fallback
from fire_plugin.trajectory import MAX_ABS_COORDINATE, plausible_points

from ..files import read_jsonl  # noqa: F401  (the evaluation JSONL's reader, re-exported)


def sidecar(out_jsonl, kind: str) -> Path:
    """``<dir>/<split>.<kind>.json`` next to ``<dir>/<split>.jsonl``."""
    out = Path(out_jsonl)
    return out.with_name(f"{out.stem}.{kind}.json")


@dataclass(frozen=True)
class EvalRecords(MethodRecords):
    """:class:`MethodRecords` plus the single response's ``reward_single[S, 1]`` and ``valid_single[S, 1]``."""

    reward_single: np.ndarray
    valid_single: np.ndarray


def _candidate(cand, where: str, shape: tuple) -> tuple[np.ndarray | None, float]:
    """``(waypoints, reward)`` of one JSONL candidate, ``(None, 0.0)`` when invalid; a candidate
    that cannot be read raises one ValueError naming ``where`` (file, line, candidate)."""
    if not isinstance(cand, dict) or "waypoints" not in cand or "reward" not in cand:
        raise ValueError(f"{where}: a candidate needs 'waypoints' and 'reward'")
    reward = cand["reward"]
    if isinstance(reward, bool) or not isinstance(reward, (int, float)):
        raise ValueError(f"{where}: 'reward' is not a number ({reward!r})")
    if cand["waypoints"] is None or not cand.get("valid", True):
        return None, 0.0
    try:
        points = np.asarray(cand["waypoints"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: 'waypoints' is not a list of numbers") from None
    if points.shape != shape:
        raise ValueError(f"{where}: 'waypoints' has shape {points.shape}, the ground truth {shape}")
    # Non-finite or absurd answers (older records kept them as valid) are invalid, not a failed report.
    if not plausible_points(points) or not math.isfinite(reward):
        return None, 0.0
    return points, float(reward)


def _ground_truth(row: dict, where: str, shape: tuple | None) -> np.ndarray:
    try:
        gt = np.asarray(row["gt"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: 'gt' is not a list of numbers") from None
    if gt.ndim != 2 or (shape is not None and gt.shape != shape):
        raise ValueError(
            f"{where}: 'gt' has shape {gt.shape}, expected "
            + (f"{shape} (line 1's)" if shape is not None else "[T, D] waypoints")
        )
    if not plausible_points(gt):
        raise ValueError(f"{where}: 'gt' must be finite and within +-{MAX_ABS_COORDINATE:g}")
    return gt


def load_eval_records(path, fallback=None):
    """``(ids, scene_ids, gt[S, T, D], EvalRecords)`` from an eval JSONL, fallback applied.

    ``fallback`` defaults to the one in the ``<split>.config.json`` sidecar (else "zeros").
    An invalid candidate's reward is 0 whatever the line says, and a candidate with non-finite
    or absurd waypoints (beyond ``MAX_ABS_COORDINATE``) or a non-finite reward is invalid. A line
    that cannot be read (a field missing, ground truth not finite, a shape that does not match)
    raises one ValueError naming the file and the line.
    """
    rows = read_jsonl(path)
    if not rows:
        raise ValueError(f"{path}: no records")
    if fallback is None:
        cfg = sidecar(path, "config")
        fallback = json.loads(cfg.read_text())["settings"]["fallback"] if cfg.exists() else "zeros"
    ids, scenes, gt, single, group, reward_single, reward = [], [], [], [], [], [], []
    for n, row in enumerate(rows, start=1):
        where = f"{path}: line {n}"
        for key in ("sample_id", "scene_id", "gt", "single", "group"):
            if key not in row:
                raise ValueError(f"{where}: field {key!r} is missing")
        if len(row["group"]) != len(rows[0]["group"]) or not row["group"]:
            raise ValueError(f"{where}: {len(row['group'])} group candidates, line 1 has {len(rows[0]['group'])}")
        ids.append(row["sample_id"])
        scenes.append(row["scene_id"])
        gt.append(_ground_truth(row, where, gt[0].shape if gt else None))
        points, r = _candidate(row["single"], f"{where}: single candidate", gt[-1].shape)
        single.append([points])
        reward_single.append([r])
        cands = [_candidate(c, f"{where}: group candidate {g}", gt[-1].shape) for g, c in enumerate(row["group"])]
        group.append([points for points, _ in cands])
        reward.append([r for _, r in cands])
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: duplicate sample ids")
    gt = np.stack(gt)
    T, D = gt.shape[1:]
    fill = fallback if isinstance(fallback, str) else np.asarray(fallback, dtype=np.float64)
    pred_single, valid_single = apply_fallback(single, fill, num_points=T, dim=D)
    pred, valid = apply_fallback(group, fill, num_points=T, dim=D)
    return (
        ids,
        scenes,
        gt,
        EvalRecords(
            pred_single=pred_single,
            pred=pred,
            reward=np.where(valid, reward, 0.0),
            valid=valid,
            reward_single=np.where(valid_single, reward_single, 0.0),
            valid_single=valid_single,
        ),
    )
