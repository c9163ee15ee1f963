"""Evaluation statistics on per-sample records (paper Sec. 4, Tables tab:all_models,
tab:robustness, App. C/E; docs/design.md, "Metric conventions").

Shapes: ``S`` samples, ``G`` candidates per sample, ``T`` waypoints, ``D`` coordinates. The
task's facts (``T``, ``D``, the named horizons as indices into ``T``, the severe-error threshold,
the winsorizing caps) are the caller's: each task's config (the recipe's conf/task/*.yaml) gives
them, so nothing here names a task (driving: 6 x 2-D waypoints 0.5 s apart, horizons {1s: 1, 2s: 3,
3s: 5}, 10 m, caps 3/5/10/20 m).

Conventions (fixed by the paper's numbers, see docs/design.md, "Metric conventions"):

* per-waypoint error ``e_t = ||p_t - p*_t||_2``;
* ``Avg L2`` of a candidate is the mean of ``e_t`` over all ``T`` waypoints;
* ``L2@ks`` is the error AT the waypoint of horizon k (``e_1.0``, ``e_2.0``, ``e_3.0``);
  the cumulative ST-P3/VAD convention (mean of ``e_1 .. e_k``) is reported separately as
  ``l2_cum@ks``;
* every per-candidate metric is averaged within sample (over G), then across samples;
* invalid candidates keep reward 0 and enter L2 through a fallback trajectory
  (:func:`apply_fallback`, all-zero waypoints by default);
* quantiles are numpy's default linear method; standard deviations use ``ddof=0``.

Only numpy is used: the plugin is torch + numpy only (docs/design.md, "Layout"), so Spearman is
computed here with average ranks instead of importing ``scipy.stats`` (tests check it
against ``scipy.stats.spearmanr``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .bootstrap import (
    BootstrapResult,
    CandidateCVaR,
    CandidateQuantile,
    SampleMean,
    SampleRatio,
    Statistic,
    clustered_paired_bootstrap,
)
from .trajectory import MAX_ABS_COORDINATE, plausible_points

#: Quantiles reported for the candidate Avg L2 distribution (App. C).
CANDIDATE_QUANTILES: dict[str, float] = {"median": 0.5, "p90": 0.9, "p95": 0.95, "p99": 0.99}


def _array(x, name: str, ndim: int, dtype=np.float64) -> np.ndarray:
    arr = np.asarray(x, dtype=dtype)
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def apply_fallback(
    candidates: Sequence[Sequence[np.ndarray | None]], fallback="zeros", *, num_points: int, dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Stack parsed candidates ``[S][G]`` (array ``[T, D]`` or None) into ``pred[S, G, T, D]``.

    Returns ``(pred, valid[S, G])``. A None, non-finite or absurd candidate (a coordinate beyond
    ``MAX_ABS_COORDINATE``, whose error could overflow) is invalid and replaced by the fallback
    trajectory: ``"zeros"`` (the ego stays put, docs/design.md, "Conventions" (Evaluation)) or an
    explicit array ``[T, D]`` (shared) or ``[S, T, D]`` (per sample). A candidate of the wrong
    shape is a caller error (parsing already returns None for a wrong count) -> ValueError.
    """
    n_samples = len(candidates)
    if n_samples == 0:
        raise ValueError("apply_fallback: no samples")
    n_cand = len(candidates[0])
    if isinstance(fallback, str):
        if fallback != "zeros":
            raise ValueError(f"apply_fallback: unknown fallback {fallback!r} (use 'zeros' or an array)")
        fill = np.zeros((n_samples, num_points, dim))
    else:
        fill = np.asarray(fallback, dtype=np.float64)
        if fill.shape == (num_points, dim):
            fill = np.broadcast_to(fill, (n_samples, num_points, dim))
        elif fill.shape != (n_samples, num_points, dim):
            raise ValueError(
                f"apply_fallback: fallback shape {fill.shape} is neither "
                f"{(num_points, dim)} nor {(n_samples, num_points, dim)}"
            )
        if not plausible_points(fill):
            raise ValueError(f"apply_fallback: fallback must be finite and within +-{MAX_ABS_COORDINATE:g}")
    pred = np.empty((n_samples, n_cand, num_points, dim))
    valid = np.zeros((n_samples, n_cand), dtype=bool)
    for s, group in enumerate(candidates):
        if len(group) != n_cand:
            raise ValueError(f"apply_fallback: sample {s} has {len(group)} candidates, sample 0 has {n_cand}")
        for g, cand in enumerate(group):
            if cand is not None:
                cand = np.asarray(cand, dtype=np.float64)
                if cand.shape != (num_points, dim):
                    raise ValueError(
                        f"apply_fallback: sample {s} candidate {g} has shape {cand.shape}, expected {(num_points, dim)}"
                    )
                if plausible_points(cand):
                    pred[s, g], valid[s, g] = cand, True
                    continue
            pred[s, g] = fill[s]
    return pred, valid


def waypoint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean error per waypoint ``e[S, G, T] = ||pred[s, g, t] - gt[s, t]||_2``."""
    pred = _array(pred, "pred [S, G, T, D] (apply_fallback first)", 4)
    gt = _array(gt, "gt [S, T, D]", 3)
    if pred.shape[:1] + pred.shape[2:] != gt.shape:
        raise ValueError(f"waypoint_errors: pred {pred.shape} does not match gt {gt.shape}")
    return np.linalg.norm(pred - gt[:, None], axis=-1)


def candidate_avg_l2(e: np.ndarray) -> np.ndarray:
    """Avg L2 of every candidate, ``[S, G]``: mean of ``e_t`` over all T waypoints."""
    return _array(e, "e [S, G, T]", 3).mean(axis=-1)


def l2_per_sample(e: np.ndarray, horizons: Mapping[str, int]) -> dict[str, np.ndarray]:
    """Per-sample L2 metrics ``{name: [S]}``, each computed per candidate then averaged over G.

    Keys: ``avg_l2``; ``l2@<h>`` = error AT waypoint index ``horizons[h]`` (the paper's
    convention); ``l2_cum@<h>`` = mean of ``e`` over waypoints ``0..horizons[h]`` (ST-P3/VAD).
    """
    e = _array(e, "e [S, G, T]", 3)
    out = {"avg_l2": e.mean(axis=-1).mean(axis=1)}
    for name, k in horizons.items():
        if not 0 <= int(k) < e.shape[-1]:
            raise ValueError(f"l2_per_sample: horizon {name!r} index {k} outside 0..{e.shape[-1] - 1}")
        out[f"l2@{name}"] = e[..., k].mean(axis=1)
    for name, k in horizons.items():
        out[f"l2_cum@{name}"] = e[..., : k + 1].mean(axis=-1).mean(axis=1)
    return out


def l2_metrics(e: np.ndarray, horizons: Mapping[str, int]) -> dict[str, float]:
    """Dataset L2 metrics (tab:all_models): the across-sample mean of :func:`l2_per_sample`."""
    return {name: float(v.mean()) for name, v in l2_per_sample(e, horizons).items()}


def quantile(values: np.ndarray, q: float) -> float:
    """Linear (numpy default) ``q``-quantile, ``q`` in [0, 1], of all values (flattened)."""
    return float(np.quantile(np.asarray(values, dtype=np.float64).ravel(), q))


def candidate_percentiles(cand_l2: np.ndarray, quantiles: Mapping[str, float] | None = None) -> dict[str, float]:
    """Median/P90/P95/P99 over all ``S * G`` candidate Avg L2 values (linear quantiles)."""
    values = _array(cand_l2, "cand_l2 [S, G]", 2).ravel()
    quantiles = CANDIDATE_QUANTILES if quantiles is None else quantiles
    return {name: quantile(values, q) for name, q in quantiles.items()}


def cvar(values: np.ndarray, alpha: float) -> float:
    """CVaR_alpha: mean of the values ``>=`` their linear ``alpha``-quantile (values flattened)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"cvar: alpha must be in [0, 1], got {alpha}")
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise ValueError("cvar: values must be a non-empty finite array")
    return float(values[values >= np.quantile(values, alpha)].mean())


def worst_of_g(cand_l2: np.ndarray) -> np.ndarray:
    """Per-sample worst candidate Avg L2, ``[S]`` (its mean is "Worst-of-G mean")."""
    return _array(cand_l2, "cand_l2 [S, G]", 2).max(axis=1)


def within_sample_std(cand_l2: np.ndarray) -> np.ndarray:
    """Per-sample population std (``ddof=0``) of candidate Avg L2 over G, ``[S]``."""
    return _array(cand_l2, "cand_l2 [S, G]", 2).std(axis=1)


def any_above(cand_l2: np.ndarray, threshold: float) -> np.ndarray:
    """Per-sample flag: some candidate's Avg L2 ``> threshold`` metres, ``bool[S]``."""
    return (_array(cand_l2, "cand_l2 [S, G]", 2) > threshold).any(axis=1)


def winsorized(cand_l2: np.ndarray, cap: float) -> np.ndarray:
    """Per-sample mean over G of candidate Avg L2 clipped at ``cap``, ``[S]``."""
    return np.minimum(_array(cand_l2, "cand_l2 [S, G]", 2), cap).mean(axis=1)


def distribution_summary(cand_l2: np.ndarray, threshold: float, caps: Sequence[float] = ()) -> dict[str, float]:
    """Tail statistics of candidate Avg L2 ``[S, G]`` (tab:robustness, App. C and E).

    Percentiles and CVaR pool all ``S * G`` candidates; worst-of-G, within-sample std,
    any>threshold rate and winsorized means are per sample, then averaged over samples.
    """
    cand_l2 = _array(cand_l2, "cand_l2 [S, G]", 2)
    out = {"mean": float(cand_l2.mean(axis=1).mean())}
    out.update(candidate_percentiles(cand_l2))
    out["cvar95"] = cvar(cand_l2, 0.95)
    out["cvar99"] = cvar(cand_l2, 0.99)
    out["worst_of_g"] = float(worst_of_g(cand_l2).mean())
    out["within_std"] = float(within_sample_std(cand_l2).mean())
    out["any_above_rate"] = float(any_above(cand_l2, threshold).mean())
    for cap in caps:
        out[f"winsor@{cap:g}"] = float(winsorized(cand_l2, cap).mean())
    return out


def sample_group_stats(rewards: np.ndarray, valid: np.ndarray):
    """Sample-level group statistics (Eq. 3): ``(mean[S], std[S], valid_frac[S])``.

    Invalid candidates enter mean and population std (``ddof=0``) with reward 0, so a
    non-zero reward recorded for an invalid candidate is ignored.
    """
    rewards = _array(rewards, "rewards [S, G]", 2)
    valid = _array(valid, "valid [S, G]", 2, dtype=bool)
    if rewards.shape != valid.shape:
        raise ValueError(f"sample_group_stats: rewards {rewards.shape} != valid {valid.shape}")
    rewards = np.where(valid, rewards, 0.0)
    return rewards.mean(axis=1), rewards.std(axis=1), valid.mean(axis=1)


def persistent(
    stats_or_rewards, valid: np.ndarray | None = None, *, mean_max: float, std_max: float, min_valid: float
) -> np.ndarray:
    """Frozen evaluation detector (Sec. 3.3): ``mean <= mean_max & std <= std_max & valid >= min_valid``.

    ``stats_or_rewards`` is either a rewards array ``[S, G]`` (then ``valid`` is required) or
    an object with ``mean``, ``std`` and ``valid_frac`` per sample (e.g. ``groups.GroupStats``;
    torch tensors are accepted). The thresholds are plain floats (the paper's frozen values are
    0.4457839238, 0.0747977498, 0.5). Returns ``bool[S]``.
    """
    if all(hasattr(stats_or_rewards, a) for a in ("mean", "std", "valid_frac")):
        mean, std, frac = (
            np.asarray(getattr(stats_or_rewards, a), dtype=np.float64) for a in ("mean", "std", "valid_frac")
        )
    elif valid is None:
        raise ValueError("persistent: pass valid[S, G] with a rewards array")
    else:
        mean, std, frac = sample_group_stats(stats_or_rewards, valid)
    return (mean <= mean_max) & (std <= std_max) & (frac >= min_valid)


def recovery_rate(reference_persistent: np.ndarray, current_persistent: np.ndarray) -> float:
    """Fraction of reference-persistent samples that are detector-negative now (nan if none)."""
    ref = _array(reference_persistent, "reference_persistent [S]", 1, dtype=bool)
    cur = _array(current_persistent, "current_persistent [S]", 1, dtype=bool)
    if ref.shape != cur.shape:
        raise ValueError(f"recovery_rate: reference {ref.shape} != current {cur.shape}")
    n_ref = int(ref.sum())
    return float("nan") if n_ref == 0 else float((ref & ~cur).sum() / n_ref)


def _pair(x, y, name: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = _array(x, f"{name}: x", 1), _array(y, f"{name}: y", 1)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"{name}: x and y need the same length >= 2, got {x.shape} and {y.shape}")
    return x, y


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation; nan when either input is constant."""
    x, y = _pair(x, y, "pearson")
    dx, dy = x - x.mean(), y - y.mean()
    denom = np.sqrt(np.dot(dx, dx) * np.dot(dy, dy))
    return float("nan") if denom == 0 else float(np.dot(dx, dy) / denom)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks; tied values share the mean of the ranks they occupy."""
    x = _array(x, "average_ranks: x", 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    last_rank = np.cumsum(counts)
    return (last_rank - (counts - 1) / 2.0)[inverse]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman correlation: Pearson correlation of the average ranks."""
    x, y = _pair(x, y, "spearman")
    return pearson(average_ranks(x), average_ranks(y))


def reward_l2_correlations(rewards: np.ndarray, cand_l2: np.ndarray) -> dict[str, float]:
    """Spearman and Pearson between sample reward and negative sample Avg L2 (App. D).

    Both use the sample-level G aggregates: mean reward over G vs. minus mean Avg L2 over G.
    """
    reward = _array(rewards, "rewards [S, G]", 2).mean(axis=1)
    neg_l2 = -_array(cand_l2, "cand_l2 [S, G]", 2).mean(axis=1)
    return {"spearman": spearman(reward, neg_l2), "pearson": pearson(reward, neg_l2)}


@dataclass(frozen=True)
class MethodRecords:
    """One method's evaluation outputs on the common ordered samples (fallback applied).

    ``pred_single[S, 1, T, D]``: the n=1 low-temperature response; ``pred[S, G, T, D]``: the G
    stochastic candidates, with their ``reward[S, G]`` and ``valid[S, G]``.
    """

    pred_single: np.ndarray
    pred: np.ndarray
    reward: np.ndarray
    valid: np.ndarray


def method_columns(
    records: MethodRecords,
    gt: np.ndarray,
    reference_persistent: np.ndarray,
    *,
    mean_max: float,
    std_max: float,
    min_valid: float,
    threshold: float,
    caps: Sequence[float] = (),
) -> dict[str, np.ndarray]:
    """Per-sample columns the tab:clustered statistics read (bootstrap data, module bootstrap)."""
    cand = candidate_avg_l2(waypoint_errors(records.pred, gt))
    if np.shape(records.reward) != cand.shape:
        raise ValueError(f"reward shape {np.shape(records.reward)} != candidates {cand.shape}")
    reward_mean, _, _ = sample_group_stats(records.reward, records.valid)
    now = persistent(records.reward, records.valid, mean_max=mean_max, std_max=std_max, min_valid=min_valid)
    ref = _array(reference_persistent, "reference_persistent [S]", 1, dtype=bool)
    if ref.shape != now.shape:
        raise ValueError(f"reference_persistent has {ref.size} samples, records have {now.size}")
    cols = {
        "single_avg_l2": candidate_avg_l2(waypoint_errors(records.pred_single, gt)).mean(axis=1),
        "cand_avg_l2": cand,
        "avg_l2": cand.mean(axis=1),
        "reward": reward_mean,
        "worst": worst_of_g(cand),
        "within_std": within_sample_std(cand),
        "any_above": any_above(cand, threshold),
        "persistent": now,
        "reference": ref,
        "recovered": ref & ~now,
    }
    for cap in caps:
        cols[f"winsor@{cap:g}"] = winsorized(cand, cap)
    return cols


def clustered_rows(group_size: int, caps: Sequence[float], threshold: float) -> dict[str, Statistic]:
    """The 13 rows of tab:clustered (plus optional winsorized means) as bootstrap statistics;
    ``threshold`` (m) names the severe-error rate row (``Any >10m rate`` at the paper's 10 m)."""
    g = group_size
    rows: dict[str, Statistic] = {
        "Single-sample Avg. L2": SampleMean("single_avg_l2"),
        f"G={g} Avg. L2": SampleMean("avg_l2"),
        f"G={g} reward": SampleMean("reward", better="higher"),
        "Candidate P90": CandidateQuantile("cand_avg_l2", 0.90),
        "Candidate P95": CandidateQuantile("cand_avg_l2", 0.95),
        "Candidate P99": CandidateQuantile("cand_avg_l2", 0.99),
        "Candidate CVaR95": CandidateCVaR("cand_avg_l2", 0.95),
        "Candidate CVaR99": CandidateCVaR("cand_avg_l2", 0.99),
        f"Worst-of-{g} mean": SampleMean("worst"),
        "Within-sample std": SampleMean("within_std"),
        f"Any >{threshold:g}m rate": SampleMean("any_above"),
        "Current persistent rate": SampleMean("persistent"),
        "Reference recovery rate": SampleRatio("recovered", "reference", better="higher"),
    }
    for cap in caps:
        rows[f"Winsorized mean @{cap:g}m"] = SampleMean(f"winsor@{cap:g}")
    return rows


def tab_clustered(
    method: MethodRecords,
    baseline: MethodRecords,
    gt: np.ndarray,
    scene_ids,
    reference_persistent: np.ndarray,
    *,
    mean_max: float,
    std_max: float,
    min_valid: float,
    n_boot: int = 10000,
    seed: int = 0,
    names=("FIRE-VLA", "Standard GRPO"),
    caps: Sequence[float] = (),
    threshold: float,
) -> dict[str, BootstrapResult]:
    """tab:clustered: every row's paired delta (method - baseline), percentile CI and verdict.

    Rates (any>threshold, persistent, recovery) are fractions; the report prints them in pp.
    ``reference_persistent`` is the frozen detector applied to the reference (SFT) model.
    """
    if np.shape(method.pred) != np.shape(baseline.pred):
        raise ValueError(f"method pred {np.shape(method.pred)} != baseline {np.shape(baseline.pred)}")
    kw = dict(mean_max=mean_max, std_max=std_max, min_valid=min_valid, threshold=threshold, caps=caps)
    cols_m = method_columns(method, gt, reference_persistent, **kw)
    cols_b = method_columns(baseline, gt, reference_persistent, **kw)
    rows = clustered_rows(np.shape(method.pred)[1], caps, threshold)
    return clustered_paired_bootstrap(rows, cols_m, cols_b, scene_ids, n_boot=n_boot, seed=seed, names=names)
