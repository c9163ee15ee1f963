"""Qualitative selection protocol (paper Appendix "Qualitative Selection Protocol") and the BEV panel.

Four categories are fixed before rendering, each with a numeric criterion on the paired
sample-level G statistics (group mean and population std of candidate Avg. L2, frozen-detector
flags) and a ranking score; ``names = (reference, baseline, method)`` (SFT, GRPO, FIRE-VLA):

(a) RL-induced degradation: baseline mean L2 much higher than the reference, method near it;
(b) persistent failure: the frozen detector flags the baseline and not the method;
(c) non-catastrophic stochastic instability: every candidate of every method under the normal
    cap, a large baseline within-sample std that the method at least halves, lower method mean;
(d) counterexample: the baseline clearly better than the method.

Common filter (normal scale, all candidates drawable): every candidate of every method is valid
and its Avg. L2 is at most ``cap``. Categories are filled in the order (a)-(d), each taking its
best-scoring sample from a scene not used yet (ties: the earlier sample). The paper's manual
audit of roadway direction vs. ground-truth turn and image quality is not automated here; a
category without an eligible sample is reported as such and gets no panel.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from ..files import atomic_savefig
from .tables import ReportData


@dataclass(frozen=True)
class QualitativeCriteria:
    cap: float = 10.0  # m; normal-scale cap on every candidate Avg. L2
    degrade_min: float = 0.5  # (a) baseline - reference >= max(degrade_min, degrade_ratio * reference)
    degrade_ratio: float = 0.5
    near: float = 0.25  # (a) |method - reference| <= near * (baseline - reference)
    std_min: float = 0.25  # (c) baseline within-sample std >= std_min
    std_factor: float = 2.0  # (c) baseline std >= std_factor * method std
    counter_min: float = 0.25  # (d) method - baseline >= max(counter_min, counter_ratio * baseline)
    counter_ratio: float = 0.25

    def scaled(self, factor: float) -> QualitativeCriteria:
        """The same criteria with every length (m) times ``factor`` (ratios unchanged), for a task
        whose errors live on another scale (reaching: 0.01, errors of centimetres)."""
        return replace(
            self,
            cap=self.cap * factor,
            degrade_min=self.degrade_min * factor,
            std_min=self.std_min * factor,
            counter_min=self.counter_min * factor,
        )

    def describe(self) -> dict[str, str]:
        return {
            "a": f"baseline mean L2 - reference mean L2 >= max({self.degrade_min:g} m, "
            f"{self.degrade_ratio:g} x reference) and |method - reference| <= {self.near:g} x that "
            "gap; ranked by the gap minus |method - reference|",
            "b": "frozen detector positive for the baseline and negative for the method; ranked by "
            "baseline mean L2 - method mean L2",
            "c": f"all candidates < {self.cap:g} m, baseline within-sample std >= {self.std_min:g} m and "
            f">= {self.std_factor:g} x the method's, method mean L2 below the baseline's; ranked by "
            "the std reduction",
            "d": f"method mean L2 - baseline mean L2 >= max({self.counter_min:g} m, {self.counter_ratio:g} x "
            "baseline); ranked by that difference",
        }


CATEGORIES = {
    "a": "RL-induced degradation",
    "b": "Persistent failure",
    "c": "Non-catastrophic stochastic instability",
    "d": "Counterexample",
}


@dataclass
class Selection:
    key: str
    title: str
    criterion: str
    eligible: int  # samples meeting the criterion (before the distinct-scene rule)
    index: int | None = None
    sample_id: str | None = None
    scene_id: str | None = None
    score: float | None = None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _per_sample(data: ReportData) -> dict:
    out = {}
    for name in data.names:
        cand = data.cand_l2(name)
        out[name] = {
            "mean": cand.mean(1),
            "std": cand.std(1),
            "max": cand.max(1),
            "valid": data.records[name].valid.all(1),
            "persistent": data.persistent(name),
        }
    return out


def select_qualitative(data: ReportData, criteria: QualitativeCriteria = QualitativeCriteria()) -> list[Selection]:
    """One :class:`Selection` per category (``index`` None when no sample qualifies)."""
    ref, base, meth = data.names
    s = _per_sample(data)
    c = criteria
    r, b, m = s[ref], s[base], s[meth]
    worst = np.max([s[n]["max"] for n in data.names], axis=0)
    ok = np.all([s[n]["valid"] for n in data.names], axis=0) & (worst <= c.cap)
    gap, near = b["mean"] - r["mean"], np.abs(m["mean"] - r["mean"])
    rules = {
        "a": (
            ok & (gap >= np.maximum(c.degrade_min, c.degrade_ratio * r["mean"])) & (near <= c.near * gap),
            gap - near,
        ),
        "b": (ok & b["persistent"] & ~m["persistent"], b["mean"] - m["mean"]),
        "c": (
            ok
            & (worst < c.cap)
            & (b["std"] >= c.std_min)
            & (b["std"] >= c.std_factor * m["std"])
            & (m["mean"] < b["mean"]),
            b["std"] - m["std"],
        ),
        "d": (
            ok & (m["mean"] - b["mean"] >= np.maximum(c.counter_min, c.counter_ratio * b["mean"])),
            m["mean"] - b["mean"],
        ),
    }
    text, used, picks = c.describe(), set(), []
    for key, (eligible, score) in rules.items():
        sel = Selection(key, CATEGORIES[key], text[key], int(eligible.sum()))
        order = sorted(np.flatnonzero(eligible), key=lambda i: (-score[i], i))
        for i in order:
            if data.scenes[i] not in used:
                used.add(data.scenes[i])
                sel.index, sel.sample_id, sel.scene_id, sel.score = int(i), data.ids[i], data.scenes[i], float(score[i])
                break
        picks.append(sel)
    return picks


COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def _extent(points: np.ndarray, pad: float = 0.12) -> tuple[float, float, float]:
    """Centre (x, y) and half-width of a square box around ``points[..., 2]``."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = max(float((hi - lo).max()) / 2 * (1 + pad), 1.0)
    centre = (lo + hi) / 2
    return float(centre[0]), float(centre[1]), half


def _draw_front(ax, sel: Selection, images: dict) -> None:
    """The sample's front image (or a note that it is unavailable), titled with its category."""
    path = images.get(sel.sample_id)
    if path is not None:
        with Image.open(path) as im:
            ax.imshow(np.asarray(im.convert("RGB")))
    else:
        ax.text(0.5, 0.5, "front image unavailable", ha="center", va="center")
    ax.set_axis_off()
    ax.set_title(f"({sel.key}) {sel.title}\n{sel.sample_id} [{sel.scene_id}]", fontsize=8)


def _draw_bev(ax, name: str, rec, st: dict, i: int, gt: np.ndarray, extent: tuple) -> None:
    """Method ``name``'s top-down view of sample ``i``: ground truth, every valid candidate, the ego;
    ``extent`` ``(cx, cy, half)`` is the row's shared square."""
    cx, cy, half = extent
    # ground truth under the candidates: on a straight road they run along the same line
    ax.plot(
        np.r_[0.0, gt[:, 1]],
        np.r_[0.0, gt[:, 0]],
        "k-o",
        lw=2.2,
        ms=3,
        alpha=0.6,
        label="ground truth",
        zorder=2,
    )
    for g in range(rec.pred.shape[1]):
        if rec.valid[i, g]:
            p = rec.pred[i, g][:, :2]
            ax.plot(
                np.r_[0.0, p[:, 1]],
                np.r_[0.0, p[:, 0]],
                "-",
                marker="o",
                lw=1.2,
                ms=3,
                color=COLORS[g % len(COLORS)],
                label=f"candidate {g + 1}",
                zorder=3,
            )
    ax.plot([0.0], [0.0], "k^", ms=7, zorder=4)
    flags = ", persistent" if st["persistent"][i] else ""
    invalid = int((~rec.valid[i]).sum())
    flags += f", {invalid} invalid" if invalid else ""
    ax.set_title(f"{name}\nmean {st['mean'][i]:.2f} m, std {st['std'][i]:.2f} m{flags}", fontsize=8)
    ax.set_xlim(cy + half, cy - half)  # y left: larger y drawn further left
    ax.set_ylim(cx - half, cx + half)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("y (m, left +)", fontsize=7)
    ax.set_ylabel("x (m, forward)", fontsize=7)


def bev_figure(data: ReportData, selections: list[Selection], images: dict, out_png) -> bool:
    """Rows = selected categories: front view + one BEV axes per method (ground truth and all G
    candidates), one square extent shared by the row. BEV: x forward (up), y left (drawn to the
    left). Returns False (and writes nothing) when no category has a sample."""
    rows = [sel for sel in selections if sel.index is not None]
    if not rows:
        return False
    stats = _per_sample(data)
    n_cols = 1 + len(data.names)
    fig = Figure(figsize=(3.3 * n_cols, 3.4 * len(rows)))
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for row, sel in zip(axes, rows):
        i = sel.index
        _draw_front(row[0], sel, images)
        gt = data.gt[i][:, :2]  # top-down: x, y of any-dimensional waypoints
        pts = [np.zeros((1, 2)), gt] + [data.records[n].pred[i][..., :2].reshape(-1, 2) for n in data.names]
        cx, cy, half = _extent(np.concatenate(pts))
        for ax, name in zip(row[1:], data.names):
            _draw_bev(ax, name, data.records[name], stats[name], i, gt, (cx, cy, half))
    axes[0][1].legend(fontsize=6, loc="best")
    fig.tight_layout()
    atomic_savefig(fig, out_png, dpi=110)
    return True
