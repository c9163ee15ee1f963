"""Training curves for the report, from each job's ``metrics.jsonl`` (one line per update).

GRPO runs its updates continuously; FIRE-VLA's rounds run one after another, so the rounds share
one update axis (round 2's first update follows round 1's last), which GRPO's matches: matched
budgets put both methods' last update at the same place.
"""

from __future__ import annotations

import math
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ..files import atomic_savefig, read_jsonl
from ..layout import RunLayout

#: The per-update keys the figures draw (written by engine/training/trainer.py's MetricsLog).
KEYS = (
    "reward_mean",
    "valid_fraction",
    "routed_groups",
    "psd_tokens",
    "psd_loss",
    "teacher_nll_privileged",
    "teacher_nll_student",
    "psd_capped_fraction",
)


def fire_rounds(run_dir, file: str) -> list[tuple[int, Path]]:
    """``[(round, RUN/fire/round<k>/<file>)]`` for the rounds that wrote ``file``, in round order."""
    paths = Path(run_dir).glob(f"fire/round*/{file}")
    return sorted(((int(p.parent.name[5:] or 0), p) for p in paths), key=lambda rp: rp[0])


def training_series(run_dir) -> dict[str, dict[str, list]]:
    """``{job label: {"update": [...], key: [...]}}`` for GRPO and each FIRE-VLA round that has a
    metrics file, in order; the rounds' ``update`` continues across rounds. NaNs stay NaN."""
    run = Path(run_dir)
    jobs = [("GRPO", RunLayout(run).grpo)]
    jobs += [(f"FIRE-VLA round {r}", p.parent) for r, p in fire_rounds(run, "metrics.jsonl")]
    series, offset = {}, 0
    for label, job in jobs:
        path = job / "metrics.jsonl"
        if not path.exists():
            continue
        rows = read_jsonl(path, null_as_nan=True)
        if not rows:
            continue
        start = offset if label.startswith("FIRE") else 0
        series[label] = {
            "update": [start + int(r["update"]) + 1 for r in rows],
            **{k: [float(r.get(k, math.nan)) for r in rows] for k in KEYS},
        }
        if label.startswith("FIRE"):
            offset = series[label]["update"][-1]
    return series


def _update_axes(axes, xlabel: str = "update") -> None:
    for ax in axes:
        ax.set_xlabel(xlabel)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)


def curve_figures(series: dict, figures_dir: Path) -> list[tuple[Path, str]]:
    """The two training-curve figures with the line under each; none when no job logged updates."""
    if not series:
        return []
    out = []
    fig = Figure(figsize=(10, 3.6))
    reward_ax, valid_ax = fig.subplots(1, 2)
    for label, s in series.items():
        reward_ax.plot(s["update"], s["reward_mean"], marker=".", lw=1.2, label=label)
        valid_ax.plot(s["update"], s["valid_fraction"], marker=".", lw=1.2, label=label)
    reward_ax.set_title("reward mean (Eq. 1)", fontsize=9)
    valid_ax.set_title("valid-answer rate", fontsize=9)
    _update_axes((reward_ax, valid_ax), "update (FIRE-VLA rounds in sequence)")
    reward_ax.legend(fontsize=8)
    fig.tight_layout()
    path = figures_dir / "training_reward.png"
    atomic_savefig(fig, path, dpi=110)
    out.append(
        (
            path,
            "Rollout reward mean and valid-answer rate per update, GRPO and each FIRE-VLA round on "
            "one update axis (from each job's metrics.jsonl).",
        )
    )
    fire = {label: s for label, s in series.items() if label.startswith("FIRE")}
    if fire:
        fig = Figure(figsize=(12, 3.4))
        axes = fig.subplots(1, 3)
        for label, s in fire.items():
            for ax, key in zip(axes, ("routed_groups", "psd_tokens", "psd_loss")):
                ax.plot(s["update"], s[key], marker=".", lw=1.2, label=label)
        for ax, name in zip(
            axes,
            ("routed groups (Eq. 4)", "routed answer tokens (D_B)", "capped JSD on routed answer tokens (Eq. 6-7)"),
        ):
            ax.set_title(name, fontsize=9)
        _update_axes(axes)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        path = figures_dir / "training_psd.png"
        atomic_savefig(fig, path, dpi=110)
        out.append(
            (
                path,
                "FIRE-VLA per update: prompt groups routed to PSD, routed answer tokens, and the "
                "token-mean capped JSD on them (the PSD loss before lambda).",
            )
        )
        out.append(_mechanism_figure(fire, figures_dir / "training_mechanism.png"))
    return out


def _mechanism_figure(fire: dict, path: Path) -> tuple[Path, str]:
    """Per FIRE-VLA update: the teacher's NLL of the true answer on the routed prompts with c^T and c^S,
    and the share of routed answer tokens at the JSD cap (updates that routed nothing: gaps)."""
    fig = Figure(figsize=(10, 3.4))
    nll_ax, cap_ax = fig.subplots(1, 2)
    for n, (label, s) in enumerate(fire.items()):
        colour = f"C{n}"
        nll_ax.plot(s["update"], s["teacher_nll_privileged"], marker=".", lw=1.2, color=colour, label=f"{label}, c^T")
        nll_ax.plot(
            s["update"], s["teacher_nll_student"], marker="x", lw=1.0, ls="--", color=colour, label=f"{label}, c^S"
        )
        cap_ax.plot(s["update"], s["psd_capped_fraction"], marker=".", lw=1.2, color=colour, label=label)
    nll_ax.set_title("teacher NLL of the true answer, routed prompts (nats/token)", fontsize=9)
    cap_ax.set_title("routed answer tokens at the JSD cap", fontsize=9)
    _update_axes((nll_ax, cap_ax))
    nll_ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    return path, (
        "FIRE-VLA per update: the frozen teacher's teacher-forced NLL of the true answer on the routed "
        "prompts with its privileged context c^T (solid) and with the student's c^S (dashed), and the "
        "share of routed answer tokens whose capped JSD is at the cap."
    )
