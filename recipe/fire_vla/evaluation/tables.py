"""The report's tables (paper tab:nominal, tab:stochastic, tab:all_models, tab:clustered,
tab:robustness, App. D correlations, App. E winsorized differences, recovery, validity).

Every number comes from :mod:`fire_plugin.metrics` on the per-sample records (fallback applied);
this module only arranges and formats them. Formatting follows the paper: 4 decimals, rates as
``k/S (x.xx%)``, rate differences in percentage points (pp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fire_plugin import metrics as M
from fire_plugin.router import FrozenDetector


@dataclass
class Table:
    label: str
    title: str
    header: list[str]
    rows: list[list[str]]
    values: list[dict] = field(default_factory=list)  # the unformatted numbers, one dict per row
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "label": self.label,
            "title": self.title,
            "header": self.header,
            "rows": self.rows,
            "values": self.values,
            "notes": self.notes,
        }


@dataclass
class ReportData:
    """Three methods' records on the same ordered samples: ``names = (reference, baseline, method)``.

    ``threshold`` (severe error, m), ``horizons`` (L2@<name> -> waypoint index) and ``caps``
    (winsorizing, m) are the task's settings; the defaults are driving's."""

    ids: list[str]
    scenes: list[str]
    gt: np.ndarray
    records: dict  # name -> records.EvalRecords
    names: tuple[str, str, str]
    detector: FrozenDetector
    threshold: float  # the task's facts (conf/task): severe-error threshold, horizons, winsor caps
    horizons: dict
    caps: tuple

    @property
    def size(self) -> int:
        return len(self.ids)

    @property
    def group_size(self) -> int:
        return int(self.records[self.names[0]].pred.shape[1])

    def cand_l2(self, name: str) -> np.ndarray:
        return M.candidate_avg_l2(M.waypoint_errors(self.records[name].pred, self.gt))

    def persistent(self, name: str) -> np.ndarray:
        r, d = self.records[name], self.detector
        return M.persistent(r.reward, r.valid, mean_max=d.mean_max, std_max=d.std_max, min_valid=d.min_valid)


def f4(x: float) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4f}"


def rate(k: int, n: int) -> str:
    return f"{k}/{n} (n/a)" if n == 0 else f"{k}/{n} ({100.0 * k / n:.2f}%)"


def pp(x: float, signed: bool = True) -> str:
    return "n/a" if not math.isfinite(x) else (f"{100 * x:+.2f}" if signed else f"{100 * x:.2f}")


def nominal_and_stochastic(data: ReportData) -> tuple[Table, Table, Table]:
    """tab:nominal (single-sample), tab:stochastic (G) and tab:all_models (both + cumulative L2)."""
    g, S, hs = data.group_size, data.size, list(data.horizons)
    at, cum = [f"L2@{h}" for h in hs], [f"cum. L2@{h}" for h in hs]
    nominal = Table(
        "tab:nominal",
        "Single-sample low-temperature results (n=1). Lower is better for L2.",
        ["Method", "Reward", *at, "Avg. L2", "Invalid"],
        [],
    )
    stochastic = Table(
        "tab:stochastic",
        f"G={g} stochastic evaluation; candidate metrics averaged within sample, then across samples.",
        ["Method", "Reward", "Avg. L2", "Persistent", f"Any >{data.threshold:g}m", "Invalid"],
        [],
    )
    full = Table(
        "tab:all_models",
        "Complete results. L2@ks = error AT the k-second waypoint (paper); "
        "cum. = mean error over waypoints up to k s (ST-P3/VAD convention).",
        ["Mode", "Method", "Reward", "Avg. L2", *at, *cum],
        [],
    )
    rows_g = []
    for name in data.names:
        r = data.records[name]
        single = M.l2_metrics(M.waypoint_errors(r.pred_single, data.gt), data.horizons)
        single["reward"] = float(r.reward_single.mean())
        grp = M.l2_metrics(M.waypoint_errors(r.pred, data.gt), data.horizons)
        grp["reward"] = float(r.reward.mean(axis=1).mean())
        k_pers = int(data.persistent(name).sum())
        k_any = int(M.any_above(data.cand_l2(name), data.threshold).sum())
        inv_s, inv_g = int((~r.valid_single).sum()), int((~r.valid).sum())
        nominal.rows.append(
            [name, f4(single["reward"]), *[f4(single[f"l2@{h}"]) for h in hs], f4(single["avg_l2"]), rate(inv_s, S)]
        )
        nominal.values.append({"method": name, **single, "invalid": inv_s})
        stochastic.rows.append(
            [name, f4(grp["reward"]), f4(grp["avg_l2"]), rate(k_pers, S), rate(k_any, S), rate(inv_g, S * g)]
        )
        stochastic.values.append({"method": name, **grp, "persistent": k_pers, "any_above": k_any, "invalid": inv_g})
        for mode, m, rows in (("single-sample", single, full.rows), (f"G={g}", grp, rows_g)):
            rows.append(
                [
                    mode,
                    name,
                    f4(m["reward"]),
                    f4(m["avg_l2"]),
                    *[f4(m[f"l2@{h}"]) for h in hs],
                    *[f4(m[f"l2_cum@{h}"]) for h in hs],
                ]
            )
    full.rows += rows_g
    full.values = nominal.values + stochastic.values
    return nominal, stochastic, full


def rate_rows(threshold: float) -> tuple[str, ...]:
    """The tab:clustered rows that are rates (printed in percentage points)."""
    return (f"Any >{threshold:g}m rate", "Current persistent rate", "Reference recovery rate")


def _clustered_row(name: str, res, threshold: float) -> tuple[list[str], dict]:
    """One bootstrap result as a table row (rates in percentage points) and its raw values."""
    is_rate = name in rate_rows(threshold)
    if is_rate:
        cells = [
            f"{pp(res.delta)} pp",
            f"[{pp(res.ci_low)}, {pp(res.ci_high)}] pp",
            f"{pp(res.baseline_value, False)}%",
            f"{pp(res.method_value, False)}%",
        ]
    else:
        cells = [
            f"{res.delta:+.4f}" if math.isfinite(res.delta) else "n/a",
            f"[{f4(res.ci_low)}, {f4(res.ci_high)}]",
            f4(res.baseline_value),
            f4(res.method_value),
        ]
    row = [name, cells[0], cells[1], res.interpretation, cells[2], cells[3]]
    value = {
        "metric": name,
        "delta": res.delta,
        "ci_low": res.ci_low,
        "ci_high": res.ci_high,
        "interpretation": res.interpretation,
        "baseline": res.baseline_value,
        "method": res.method_value,
        "rate": is_rate,
        "n_nan": res.n_nan,
    }
    return row, value


def clustered(data: ReportData, n_boot: int, seed: int, caps=None) -> tuple[Table, Table]:
    """tab:clustered (method - baseline, scene-clustered paired bootstrap) and App. E winsorized."""
    ref, base, meth = data.names
    d = data.detector
    caps = data.caps if caps is None else caps
    results = M.tab_clustered(
        data.records[meth],
        data.records[base],
        data.gt,
        data.scenes,
        data.persistent(ref),
        mean_max=d.mean_max,
        std_max=d.std_max,
        min_valid=d.min_valid,
        n_boot=n_boot,
        seed=seed,
        names=(meth, base),
        caps=caps,
        threshold=data.threshold,
    )
    header = ["Metric", "Δ", "95% CI", "Interpretation", base, meth]
    table = Table(
        "tab:clustered",
        f"Scene-clustered paired bootstrap ({n_boot} replicates, seed {seed}). Deltas are {meth} minus {base}.",
        header,
        [],
    )
    winsor = Table(
        "tab:winsorized",
        f"Winsorized G={data.group_size} Avg. L2 (candidate Avg. L2 clipped at "
        f"the cap, then averaged): {meth} minus {base}, same bootstrap.",
        ["Cap", "Δ", "95% CI", "Interpretation", base, meth],
        [],
    )
    for name, res in results.items():
        row, value = _clustered_row(name, res, data.threshold)
        if name.startswith("Winsorized"):
            row[0] = name.split("@")[1]
            winsor.rows.append(row)
            winsor.values.append(value)
        else:
            table.rows.append(row)
            table.values.append(value)
            if name == f"G={data.group_size} Avg. L2":
                uncapped = (["none", *row[1:]], value)
    winsor.rows.append(uncapped[0])
    winsor.values.append(uncapped[1])
    table.notes.append(
        "Rates are fractions of samples; their deltas and intervals are in percentage points. "
        "An interval touching or spanning 0 is Inconclusive. Recovery is over the "
        f"{ref} reference-persistent set."
    )
    return table, winsor


def robustness(data: ReportData) -> tuple[Table, Table]:
    """tab:robustness (severe-tail statistics) and the candidate Avg. L2 distribution (App. C)."""
    g = data.group_size
    tail = Table(
        "tab:robustness",
        f"Severe stochastic error statistics for G={g} rollouts (candidate Avg. L2, m).",
        ["Method", "CVaR95", "CVaR99", f"Worst-of-{g}", "Intra-std", f"Any >{data.threshold:g}m"],
        [],
    )
    dist = Table(
        "tab:distribution",
        "Candidate Avg. L2 distribution over all S x G candidates (m).",
        ["Method", "Candidates", "Mean", "Median", "P90", "P95", "P99"],
        [],
    )
    for name in data.names:
        cand = data.cand_l2(name)
        s = M.distribution_summary(cand, threshold=data.threshold, caps=data.caps)
        k_any = int(M.any_above(cand, data.threshold).sum())
        tail.rows.append(
            [name, f4(s["cvar95"]), f4(s["cvar99"]), f4(s["worst_of_g"]), f4(s["within_std"]), rate(k_any, data.size)]
        )
        dist.rows.append(
            [name, str(cand.size), f4(s["mean"]), f4(s["median"]), f4(s["p90"]), f4(s["p95"]), f4(s["p99"])]
        )
        tail.values.append({"method": name, **s})
        dist.values.append({"method": name, **s})
    return tail, dist


def correlations(data: ReportData) -> Table:
    """App. D: Spearman / Pearson between sample reward and negative sample Avg. L2 (G aggregates)."""
    table = Table(
        "tab:correlation",
        f"Reward vs. negative Avg. L2 on the {data.size} sample-level G={data.group_size} aggregates.",
        ["Method", "Spearman", "Pearson"],
        [],
    )
    for name in data.names:
        c = M.reward_l2_correlations(data.records[name].reward, data.cand_l2(name))
        table.rows.append([name, f4(c["spearman"]), f4(c["pearson"])])
        table.values.append({"method": name, **c})
    return table


def recovery(data: ReportData) -> Table:
    """Recovery: a reference-persistent sample that the same frozen detector now marks negative."""
    ref_name = data.names[0]
    ref = data.persistent(ref_name)
    n_ref = int(ref.sum())
    table = Table(
        "tab:recovery",
        f"Frozen-detector prevalence and recovery of the {n_ref} {ref_name} reference-persistent samples.",
        ["Method", "Persistent", "Recovered", "Still persistent"],
        [],
    )
    for name in data.names:
        now = data.persistent(name)
        rec, still = int((ref & ~now).sum()), int((ref & now).sum())
        is_ref = name == ref_name
        table.rows.append(
            [
                name,
                rate(int(now.sum()), data.size),
                "(reference)" if is_ref else rate(rec, n_ref),
                "(reference)" if is_ref else rate(still, n_ref),
            ]
        )
        table.values.append(
            {
                "method": name,
                "persistent": int(now.sum()),
                "reference": n_ref,
                "recovered": None if is_ref else rec,
                "recovery_rate": None if is_ref else M.recovery_rate(ref, now),
            }
        )
    return table


def validity(data: ReportData, fallback_text: str) -> Table:
    """Invalid answers per method and mode; they stay in every average through the fallback."""
    g, S = data.group_size, data.size
    table = Table(
        "tab:validity",
        f"Invalid answers (kept; L2 from the fallback: {fallback_text}; reward 0).",
        ["Method", "Single-sample invalid", f"G={g} invalid candidates", "Samples with any invalid"],
        [],
    )
    for name in data.names:
        r = data.records[name]
        inv_s, inv_g, any_inv = int((~r.valid_single).sum()), int((~r.valid).sum()), int((~r.valid).any(1).sum())
        table.rows.append([name, rate(inv_s, S), rate(inv_g, S * g), rate(any_inv, S)])
        table.values.append(
            {
                "method": name,
                "single_invalid": inv_s,
                "group_invalid": inv_g,
                "samples_any_invalid": any_inv,
                "samples": S,
                "candidates": S * g,
            }
        )
    return table
