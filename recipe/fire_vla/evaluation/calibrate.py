"""Freeze the evaluation-time persistent-failure detector (paper Sec. 3.2, App. C).

The thresholds are the linear 30th percentiles of the sample-level G=4 reward mean and
population std among calibration samples with valid fraction >= 0.5, computed once from the
SFT checkpoint's records on the calibration split (:meth:`fire_plugin.router.FrozenDetector.calibrate`)
and written to JSON. Every later analysis loads that file unchanged; nothing recalibrates per
method. Calibration and evaluation must share no sample and no scene: :func:`check_disjoint`
raises one :class:`CalibrationOverlapError` naming the overlap.

Command: ``python -m recipe.fire_vla stage=calibrate run_dir=RUN`` (reads RUN/eval/sft/calibration.jsonl
and the run dataset's splits.json, writes RUN/eval/detector.json).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from fire_plugin.groups import group_stats
from fire_plugin.router import FrozenDetector
from fire_plugin.settings import PAPER

from ..config import JobConfig
from ..data.splits import SplitManifest
from ..files import atomic_write_json
from .records import load_eval_records
from .view import RunView


class CalibrationOverlapError(ValueError):
    """Calibration and evaluation share samples or scenes, or records lie outside calibration."""


def _manifest(manifest) -> SplitManifest:
    return manifest if isinstance(manifest, SplitManifest) else SplitManifest.load(str(manifest))


def _listing(values, limit=5) -> str:
    values = sorted(values)
    return ", ".join(map(repr, values[:limit])) + (f" (+{len(values) - limit} more)" if len(values) > limit else "")


def check_disjoint(manifest: SplitManifest, sample_ids=(), scene_ids=()) -> None:
    """Raise if the calibration and evaluation splits overlap, or if the records used for
    calibration (``sample_ids`` with their ``scene_ids``) are not all calibration samples or
    touch an evaluation sample or scene."""
    m = _manifest(manifest)
    for name in ("calibration", "evaluation"):
        if name not in m.splits:
            raise CalibrationOverlapError(f"split manifest has no {name!r} split")
    cal_s, ev_s = set(m.samples("calibration")), set(m.samples("evaluation"))
    cal_c, ev_c = set(m.scenes("calibration")), set(m.scenes("evaluation"))
    problems = []
    if cal_s & ev_s:
        problems.append(f"samples in both calibration and evaluation: {_listing(cal_s & ev_s)}")
    if cal_c & ev_c:
        problems.append(f"scenes in both calibration and evaluation: {_listing(cal_c & ev_c)}")
    used_s, used_c = set(sample_ids), set(scene_ids)
    if used_s - cal_s:
        problems.append(f"calibration records not in the calibration split: {_listing(used_s - cal_s)}")
    if used_s & ev_s:
        problems.append(f"calibration records that are evaluation samples: {_listing(used_s & ev_s)}")
    if used_c & ev_c:
        problems.append(f"calibration records from evaluation scenes: {_listing(used_c & ev_c)}")
    if problems:
        raise CalibrationOverlapError("calibration/evaluation overlap: " + "; ".join(problems))


def calibrate_detector(
    calib_jsonl, manifest, out_json, quantile: float = PAPER.route_quantile, min_valid: float = PAPER.route_min_valid
) -> dict:
    """Calibrate :class:`FrozenDetector` on the G=4 records of ``calib_jsonl`` and freeze it to ``out_json``.

    ``manifest`` is a :class:`SplitManifest` or the path of ``splits.json``. The JSON holds the
    three thresholds (what :meth:`FrozenDetector.load` reads) plus provenance: the quantile, the
    number of samples and eligible samples, the calibration scenes and a digest of the sample ids.
    Returns that dict.
    """
    m = _manifest(manifest)
    ids, scenes, _, records = load_eval_records(calib_jsonl)
    check_disjoint(m, ids, scenes)
    stats = group_stats(records.reward, records.valid)
    detector = FrozenDetector.calibrate(stats, quantile=quantile, min_valid=min_valid)
    eligible = int((stats.valid_frac >= min_valid).sum())
    result = {
        **detector.to_dict(),
        "quantile": quantile,
        "source": str(Path(calib_jsonl).resolve()),
        "samples": len(ids),
        "eligible_samples": eligible,
        "group_size": int(records.reward.shape[1]),
        "calibration_scenes": sorted(set(scenes)),
        "sample_ids_sha256": hashlib.sha256("\n".join(ids).encode()).hexdigest(),
        "flagged_on_calibration": int(detector(stats).sum()),
        "note": "frozen: load with FrozenDetector.load; never recalibrate per method",
    }
    atomic_write_json(out_json, result)
    return result


def load_detector(path) -> tuple[FrozenDetector, dict]:
    """``(detector, the whole JSON)``: the thresholds exactly as frozen, plus provenance."""
    detector = FrozenDetector.load(path)
    return detector, json.loads(Path(path).read_text())


def check_evaluation_against(detector_info: dict, scene_ids) -> None:
    """Refuse evaluation records from the detector's calibration scenes (disjoint scenes imply
    disjoint samples)."""
    shared = set(detector_info.get("calibration_scenes", ())) & set(scene_ids)
    if shared:
        raise CalibrationOverlapError(f"evaluation records come from calibration scenes: {_listing(shared)}")


def run_calibrate(cfg: JobConfig) -> dict:
    """``stage=calibrate``: freeze ``RUN/eval/detector.json`` from the SFT G=4 records on the
    calibration split (``RUN/eval/sft/calibration.jsonl``) with the run's ``algorithm.route_quantile``
    and ``route_min_valid``; ``cfg`` comes from :func:`saved_config.stage_config`."""
    view = RunView.of(cfg)
    result = calibrate_detector(
        view.layout.eval_records("sft", "calibration"),
        view.dataset()[0] / "splits.json",
        view.layout.detector,
        quantile=cfg.algorithm.route_quantile,
        min_valid=cfg.algorithm.route_min_valid,
    )
    print(json.dumps({k: v for k, v in result.items() if k != "calibration_scenes"}, indent=1))
    return result
