"""Scene-clustered paired bootstrap (paper Sec. 4 "Evaluation protocol", tab:clustered).

Convention (docs/design.md, "Conventions", Bootstrap): scenes in sorted order;
``idx = np.random.default_rng(seed).integers(0, n_scenes, (B, n_scenes))``; a replicate keeps
every sample of each drawn scene, with multiplicity; each statistic is recomputed for both
methods on the same rows; ``delta = method - baseline``; CI = linear percentiles of the
replicate deltas; a CI touching or spanning 0 is "Inconclusive".

Vectorisation: a replicate is fully described by ``counts[B, n_scenes]`` (how often each scene
was drawn). Means and rates are ratios of per-scene sums, ``counts @ sums / counts @ sizes``.
Quantiles and CVaR over candidates use the globally sorted candidate values with per-scene
prefix counts / suffix sums, so each replicate's weighted order statistic is found by a
bisection run for all replicates at once. Results equal the plain per-replicate computation
on explicitly repeated rows (tests check it); memory is O(candidates * scenes) per statistic.

``data_method`` / ``data_baseline`` are mappings ``column -> array`` whose first axis is the
sample (same ordered samples in both: the comparison is paired by sample). A statistic names
the column it reads: ``[S]`` columns for sample-level means/rates, ``[S, G]`` for candidates.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np


def scene_index(scene_ids) -> tuple[np.ndarray, np.ndarray]:
    """``(scenes, inverse)``: sorted unique scene ids and each sample's scene position."""
    scene_ids = np.asarray(scene_ids)
    if scene_ids.ndim != 1 or scene_ids.size == 0:
        raise ValueError(f"scene_ids: expected a non-empty 1-D array, got shape {scene_ids.shape}")
    return np.unique(scene_ids, return_inverse=True)


def scene_draws(n_scenes: int, n_boot: int, seed: int) -> np.ndarray:
    """The replicate scene draws ``[B, n_scenes]`` (positions into the sorted scenes)."""
    return np.random.default_rng(seed).integers(0, n_scenes, (n_boot, n_scenes))


def draw_counts(draws: np.ndarray, n_scenes: int) -> np.ndarray:
    """``counts[b, c]`` = how many times replicate b drew scene c."""
    n_boot = draws.shape[0]
    flat = (draws + n_scenes * np.arange(n_boot)[:, None]).ravel()
    return np.bincount(flat, minlength=n_boot * n_scenes).reshape(n_boot, n_scenes)


def _lerp(a, b, t):
    # numpy's linear-quantile interpolation, including its switch to the upper end for
    # t >= 0.5, so that results match np.quantile bit for bit.
    diff = b - a
    return np.where(t >= 0.5, b - diff * (1 - t), a + diff * t)


class RepeatedValues:
    """Values with group labels, queried under integer group multiplicities ``counts[B, n]``.

    Every query equals the same numpy computation on the values of each group repeated
    ``counts[b, group]`` times (np.quantile linear; mean of values >= that quantile).
    """

    def __init__(self, values: np.ndarray, groups: np.ndarray, n_groups: int):
        values = np.asarray(values, dtype=np.float64).ravel()
        groups = np.asarray(groups).ravel()
        if values.shape != groups.shape or values.size == 0:
            raise ValueError("RepeatedValues: values and groups need the same non-zero size")
        if not np.all(np.isfinite(values)):
            raise ValueError("RepeatedValues: values contain non-finite entries")
        order = np.argsort(values, kind="stable")
        self.sorted = values[order]
        rows = np.arange(1, values.size + 1)
        # prefix[i, c]: number of group-c values among the i smallest (i = 0..N); int32 keeps
        # the per-step gathers of the bisection small (sums are accumulated in int64).
        self.prefix = np.zeros((values.size + 1, n_groups), dtype=np.int32)
        self.prefix[rows, groups[order]] = 1
        np.cumsum(self.prefix, axis=0, out=self.prefix)
        # suffix_sum[i, c]: sum of the group-c values at sorted positions >= i.
        self.suffix_sum = np.zeros((values.size + 1, n_groups))
        self.suffix_sum[rows - 1, groups[order]] = self.sorted
        self.suffix_sum = np.cumsum(self.suffix_sum[::-1], axis=0)[::-1]
        self.sizes = self.prefix[-1].astype(np.int64)
        self._quantiles: dict[tuple[float, int], tuple[np.ndarray, np.ndarray]] = {}

    def _order_stat(self, counts: np.ndarray, rank: np.ndarray) -> np.ndarray:
        """Value of 0-based ``rank`` in each replicate's repeated multiset (vectorised bisection)."""
        lo = np.zeros(rank.shape, dtype=np.int64)
        hi = np.full(rank.shape, self.sorted.size - 1, dtype=np.int64)
        for _ in range(int(np.ceil(np.log2(max(self.sorted.size, 2)))) + 1):
            mid = (lo + hi) // 2
            # weighted number of values at sorted positions 0..mid
            below = np.einsum("bn,bn->b", counts, self.prefix[mid + 1], dtype=np.int64)
            hit = below > rank
            hi, lo = np.where(hit, mid, hi), np.where(hit, lo, mid + 1)
        return self.sorted[lo]

    def quantile(self, counts: np.ndarray, q: float) -> np.ndarray:
        """Linear ``q``-quantile per replicate, ``[B]``."""
        # P95 and CVaR95 on the same draws need the same quantile: reuse a result computed
        # for this very counts array (the entry holds it, so its id cannot be reused).
        memo = self._quantiles.get((q, id(counts)))
        if memo is not None and memo[0] is counts:
            return memo[1]
        counts_i32 = np.asarray(counts, dtype=np.int32)
        total = counts_i32 @ self.sizes
        virtual = (total - 1) * q
        below = np.floor(virtual).astype(np.int64)
        upper = np.minimum(below + 1, total - 1)
        low_v, high_v = self._order_stat(counts_i32, below), self._order_stat(counts_i32, upper)
        result = np.where(virtual >= total - 1, high_v, _lerp(low_v, high_v, virtual - below))
        self._quantiles[(q, id(counts))] = (counts, result)
        return result

    def cvar(self, counts: np.ndarray, alpha: float) -> np.ndarray:
        """Mean of the values ``>=`` the linear ``alpha``-quantile, per replicate, ``[B]``."""
        start = np.searchsorted(self.sorted, self.quantile(counts, alpha), side="left")
        counts = np.asarray(counts, dtype=np.float64)
        tail_sum = np.einsum("bn,bn->b", counts, self.suffix_sum[start])
        tail_n = np.einsum("bn,bn->b", counts, self.sizes - self.prefix[start])
        return tail_sum / tail_n


class Statistic(ABC):
    """A bootstrap statistic: ``prepare`` per-scene summaries once, ``evaluate`` on counts.

    ``evaluate(prepared, counts[B, n_scenes]) -> [B]`` (integer counts, possibly stored as
    float64); the point estimate is the evaluation with every scene counted once.
    ``better`` is "lower" or "higher" (used for the interpretation).
    """

    better = "lower"

    def cache_key(self):
        """Statistics with the same non-None key share one ``prepare`` result per method."""
        return None

    @abstractmethod
    def prepare(self, data: Mapping[str, np.ndarray], inverse: np.ndarray, n_scenes: int):
        """Per-scene summaries of one method's data (``inverse``: scene position per sample)."""

    @abstractmethod
    def evaluate(self, prepared, counts: np.ndarray) -> np.ndarray:
        """The statistic for every row of ``counts``."""


def _column(data: Mapping[str, np.ndarray], key: str, inverse: np.ndarray, ndim: int) -> np.ndarray:
    if key not in data:
        raise ValueError(f"bootstrap data has no column {key!r} (columns: {sorted(data)})")
    col = np.asarray(data[key], dtype=np.float64)
    if col.ndim != ndim or col.shape[0] != inverse.size:
        raise ValueError(f"bootstrap column {key!r}: expected {ndim}-D with {inverse.size} rows, got shape {col.shape}")
    return col


@dataclass
class SampleMean(Statistic):
    """Mean over samples of a per-sample column ``[S]`` (a rate when the column is boolean)."""

    key: str
    better: str = "lower"

    def prepare(self, data, inverse, n_scenes):
        col = _column(data, self.key, inverse, 1)
        return (
            np.bincount(inverse, weights=col, minlength=n_scenes),
            np.bincount(inverse, minlength=n_scenes).astype(np.float64),
        )

    def evaluate(self, prepared, counts):
        sums, sizes = prepared
        return (counts @ sums) / (counts @ sizes)


@dataclass
class SampleRatio(Statistic):
    """``sum(numerator) / sum(denominator)`` over samples (nan when the denominator is 0).

    E.g. recovery rate: numerator = reference-persistent and now negative, denominator =
    reference-persistent.
    """

    numerator: str
    denominator: str
    better: str = "higher"

    def prepare(self, data, inverse, n_scenes):
        num = _column(data, self.numerator, inverse, 1)
        den = _column(data, self.denominator, inverse, 1)
        return (
            np.bincount(inverse, weights=num, minlength=n_scenes),
            np.bincount(inverse, weights=den, minlength=n_scenes),
        )

    def evaluate(self, prepared, counts):
        num, den = counts @ prepared[0], counts @ prepared[1]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


class _CandidateStatistic(Statistic):
    """Shared set-up of statistics over the multiset of all candidates of a ``[S, G]`` column
    (the sorted values are prepared once per column and reused by every such statistic)."""

    def cache_key(self):
        return ("candidates", self.key)

    def prepare(self, data, inverse, n_scenes):
        col = _column(data, self.key, inverse, 2)
        return RepeatedValues(col, np.repeat(inverse, col.shape[1]), n_scenes)


@dataclass
class CandidateQuantile(_CandidateStatistic):
    """Linear ``q``-quantile over all candidates of a ``[S, G]`` column."""

    key: str
    q: float
    better: str = "lower"

    def evaluate(self, prepared, counts):
        return prepared.quantile(counts, self.q)


@dataclass
class CandidateCVaR(_CandidateStatistic):
    """CVaR_alpha over all candidates of a ``[S, G]`` column (mean of values >= the quantile)."""

    key: str
    alpha: float
    better: str = "lower"

    def evaluate(self, prepared, counts):
        return prepared.cvar(counts, self.alpha)


@dataclass
class LoopStatistic(Statistic):
    """Any ``fn(rows_data) -> float`` on the replicate's rows; a Python loop (slow path)."""

    fn: Callable[[Mapping[str, np.ndarray]], float]
    better: str = "lower"

    def prepare(self, data, inverse, n_scenes):
        members = [np.flatnonzero(inverse == c) for c in range(n_scenes)]
        return data, members

    def evaluate(self, prepared, counts):
        data, members = prepared
        out = np.empty(counts.shape[0])
        for b, row in enumerate(np.asarray(counts, dtype=np.int64)):
            rows = np.concatenate([np.tile(members[c], k) for c, k in enumerate(row) if k])
            out[b] = self.fn({name: np.asarray(v)[rows] for name, v in data.items()})
        return out


@dataclass
class BootstrapResult:
    """One statistic's paired comparison; ``replicates`` holds the B replicate deltas."""

    name: str
    delta: float
    ci_low: float
    ci_high: float
    interpretation: str
    method_value: float
    baseline_value: float
    better: str
    n_boot: int
    n_nan: int
    replicates: np.ndarray = field(repr=False)


def interpret(ci_low: float, ci_high: float, better: str, method: str, baseline: str) -> str:
    """ "<method> better" / "<baseline> better", or "Inconclusive" if the CI touches/spans 0."""
    if better not in ("lower", "higher"):
        raise ValueError(f"better must be 'lower' or 'higher', got {better!r}")
    if not (np.isfinite(ci_low) and np.isfinite(ci_high)) or ci_low <= 0.0 <= ci_high:
        return "Inconclusive"
    method_lower = ci_high < 0.0
    return f"{method} better" if method_lower == (better == "lower") else f"{baseline} better"


def clustered_paired_bootstrap(
    statistics,
    data_method: Mapping[str, np.ndarray],
    data_baseline: Mapping[str, np.ndarray],
    scene_ids,
    n_boot: int = 10000,
    seed: int = 0,
    ci=(2.5, 97.5),
    names=("method", "baseline"),
):
    """Scene-clustered paired bootstrap of ``method - baseline`` (module docstring).

    ``statistics`` is a :class:`Statistic` (returns one :class:`BootstrapResult`) or a dict
    ``name -> Statistic`` (returns a dict of results in the same order). ``names`` are the
    method and baseline names used in the interpretation.
    """
    single = isinstance(statistics, Statistic)
    stats = {"statistic": statistics} if single else dict(statistics)
    for name, stat in stats.items():
        if not isinstance(stat, Statistic):
            raise ValueError(f"statistic {name!r} is not a Statistic (wrap a function in LoopStatistic)")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    scenes, inverse = scene_index(scene_ids)
    n_scenes = scenes.size
    # float64 holds the integer counts exactly and lets the means use BLAS matrix-vector products
    counts = draw_counts(scene_draws(n_scenes, n_boot, seed), n_scenes).astype(np.float64)
    full = np.ones((1, n_scenes))
    results, cache = {}, {}
    for name, stat in stats.items():
        key = stat.cache_key()
        if key is None or key not in cache:
            prepared = (stat.prepare(data_method, inverse, n_scenes), stat.prepare(data_baseline, inverse, n_scenes))
            if key is not None:
                cache[key] = prepared
        prep_m, prep_b = prepared if key is None else cache[key]
        point_m, point_b = stat.evaluate(prep_m, full)[0], stat.evaluate(prep_b, full)[0]
        deltas = stat.evaluate(prep_m, counts) - stat.evaluate(prep_b, counts)
        n_nan = int(np.isnan(deltas).sum())
        if n_nan == n_boot:
            low = high = float("nan")
        else:
            low, high = (float(v) for v in np.nanpercentile(deltas, ci))
        results[name] = BootstrapResult(
            name=name,
            delta=float(point_m - point_b),
            ci_low=low,
            ci_high=high,
            interpretation=interpret(low, high, stat.better, *names),
            method_value=float(point_m),
            baseline_value=float(point_b),
            better=stat.better,
            n_boot=n_boot,
            n_nan=n_nan,
            replicates=deltas,
        )
    return results["statistic"] if single else results
