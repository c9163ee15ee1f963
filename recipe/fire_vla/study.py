"""The study: GRPO, FIRE-VLA and its ablations over several training seeds, from one SFT checkpoint.

``python -m recipe.fire_vla.study [study.seeds=[1,2]] [study.arms=[grpo,fire,...]] [key=value ...]``

The paper compares one run per method; its own limits section names what that cannot separate
(failure routing, privileged distillation, teacher promotion, seed variation). Each arm here is
one ablation key set away from FIRE-VLA (:data:`ARMS`), run through the same entry, round
controller and evaluation as the demo; each seed sets ``trainer.seed`` (the prompt order and every
rollout's sampling), never the data, the SFT model or the evaluation's sampling seed. Layout::

    RUN/data, RUN/base_model, RUN/sft      shared: the dataset and the common SFT checkpoint
    RUN/study/<arm>/seed<s>/               one run per arm and seed (grpo/ or fire/, eval/)
    RUN/study/study.json, study.md         per arm the mean and across-seed spread, FIRE-VLA minus
                                           GRPO per seed and pooled

Every stage is skipped when its output is complete, so a re-run resumes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .config import compose_config
from .evaluation.records import sidecar
from .files import atomic_write_json, atomic_write_text
from .layout import RunLayout
from .signals import controller_main, run_child
from .validation import exit_on_invalid

#: Arm name -> (what it is, the overrides that make it). FIRE-VLA's ablations change one key each.
ARMS: dict[str, tuple[str, list[str]]] = {
    "grpo": ("standard GRPO (no route, no teacher)", ["algorithm=grpo"]),
    "fire": ("FIRE-VLA as in the paper", ["algorithm=fire"]),
    "noisy_teacher": (
        "FIRE-VLA, teacher reads the student's context c^S",
        ["algorithm=fire", "algorithm.teacher_context=student"],
    ),
    "random_route": (
        "FIRE-VLA, a random subset of the valid groups, the gate's size",
        ["algorithm=fire", "algorithm.route=random"],
    ),
    "valid_route": ("FIRE-VLA, every valid group routed", ["algorithm=fire", "algorithm.route=valid"]),
    "frozen_teacher": (
        "FIRE-VLA, teacher kept at the SFT model",
        ["algorithm=fire", "algorithm.teacher_promotion=false"],
    ),
    "no_psd": ("FIRE-VLA's rounds without PSD (lambda 0)", ["algorithm=fire", "algorithm.psd_lambda=0"]),
}

#: The study's metrics (evaluation split): name -> (what, lower is better).
METRICS = {
    "single_avg_l2": ("single-sample Avg. L2 (m)", True),
    "single_reward": ("single-sample reward", False),
    "g_avg_l2": ("G-sample Avg. L2 (m)", True),
    "g_reward": ("G-sample reward", False),
    "g_cvar95": ("G-sample CVaR95 of candidate Avg. L2 (m)", True),
    "g_severe": ("samples with a candidate above the severe threshold", True),
}


def run_dir_of(root: Path, arm: str, seed: int) -> Path:
    return root / "study" / arm / f"seed{seed}"


def run_overrides(root: Path, arm: str, seed: int, overrides: list[str]) -> list[str]:
    """One arm and seed: the command's overrides, the shared data and SFT model, the seed, the arm."""
    own = [
        o
        for o in overrides
        if not o.lstrip("+~").startswith(("run_dir=", "study.", "trainer.seed=", "init_checkpoint=", "data.root="))
    ]
    return [
        *own,
        f"run_dir={run_dir_of(root, arm, seed)}",
        f"data.root={root / 'data'}",
        f"init_checkpoint={root / 'sft' / 'model'}",
        f"trainer.seed={seed}",
        *ARMS[arm][1],
    ]


def reuse_round_one(root: Path, seed: int) -> None:
    """``frozen_teacher``'s round 1 is ``fire``'s: the same start, the same teacher (the SFT model,
    promoted or not), the same seed and prompts. A finished one of ``fire`` is copied, not trained
    again (the round controller then skips it: ``teacher_promotion`` cannot change a round 1)."""
    import shutil

    from .engine.checkpoints import weights

    src = RunLayout(run_dir_of(root, "fire", seed)).fire_round(1)
    dst = RunLayout(run_dir_of(root, "frozen_teacher", seed)).fire_round(1)
    if dst.exists() or weights.trusted_summary(src / "done.json", src / "model", "final_weights_sha256") is None:
        return
    shutil.copytree(src, dst.with_name(dst.name + ".copy"), ignore=shutil.ignore_patterns("checkpoints", ".*lock"))
    atomic_write_json(
        dst.with_name(dst.name + ".copy") / "copied_from.json", {"round": str(src), "why": reuse_round_one.__doc__}
    )
    dst.with_name(dst.name + ".copy").rename(dst)
    print(f"=== study: frozen_teacher, seed {seed}: round 1 is fire's ({src}), copied", flush=True)


def _stage(title: str, module: str, args: list[str]) -> None:
    print(f"\n=== study: {title}", flush=True)
    code = run_child([sys.executable, "-m", module, *args])
    if code:
        raise SystemExit(f"=== study: {title}: exited with status {code}")


def run_metrics(rows: list[dict], severe: float) -> dict:
    """The :data:`METRICS` of one run's evaluation records (``evaluation.jsonl``)."""
    from fire_plugin.metrics import any_above, cvar

    cand = np.array([[c["avg_l2"] for c in r["group"]] for r in rows])
    return {
        "single_avg_l2": float(np.mean([r["single"]["avg_l2"] for r in rows])),
        "single_reward": float(np.mean([r["single"]["reward"] for r in rows])),
        "g_avg_l2": float(cand.mean()),
        "g_reward": float(np.mean([[c["reward"] for c in r["group"]] for r in rows])),
        "g_cvar95": cvar(cand, 0.95),
        "g_severe": float(any_above(cand, severe).mean()),
    }


def summarize(per_run: dict[str, dict[int, dict]], baseline: str = "grpo", method: str = "fire") -> dict:
    """Per arm each metric's mean and across-seed std (ddof=1; 0 for one seed); for every arm other than
    the baseline, arm minus baseline per seed (the same seed: the same prompt order) and pooled (the
    mean of the per-seed differences, with its across-seed std)."""
    out = {"arms": {}, "minus_baseline": {}, "baseline": baseline, "method": method}
    for arm, seeds in per_run.items():
        out["arms"][arm] = {
            m: {
                "mean": float(np.mean([s[m] for s in seeds.values()])),
                "std": float(np.std([s[m] for s in seeds.values()], ddof=1)) if len(seeds) > 1 else 0.0,
                "per_seed": {str(k): s[m] for k, s in seeds.items()},
            }
            for m in METRICS
        }
    for arm, seeds in per_run.items():
        if arm == baseline or baseline not in per_run:
            continue
        common = [k for k in seeds if k in per_run[baseline]]
        diffs = {m: [seeds[k][m] - per_run[baseline][k][m] for k in common] for m in METRICS}
        out["minus_baseline"][arm] = {
            m: {
                "per_seed": dict(zip(map(str, common), d)),
                "pooled": float(np.mean(d)),
                "std": float(np.std(d, ddof=1)) if len(d) > 1 else 0.0,
            }
            for m, d in diffs.items()
        }
    return out


#: Keys every run sets to its own place (paths, its seed): not settings of an arm.
OWN_KEYS = ("run_dir", "data.root", "init_checkpoint", "trainer.seed", "round")


def arm_settings(root: Path, arms: list[str], seeds: list[int]) -> dict:
    """What each arm ran with, from its runs' saved configs: ``shared`` (the non-default settings
    every run has alike) and per arm the rest (its ablation keys, and any setting its seeds differ in,
    as a list of values)."""
    from .saved_config import flat_settings, non_default_settings

    full, keys = {}, set()
    for arm in arms:
        for seed in seeds:
            layout = RunLayout(run_dir_of(root, arm, seed))
            saved = json.loads(((layout.grpo if arm == "grpo" else layout.fire_round(1)) / "config.json").read_text())
            full[(arm, seed)] = flat_settings(saved)
            keys |= set(non_default_settings(saved)) - set(OWN_KEYS)
    first = next(iter(full.values()))
    shared = {k: first[k] for k in sorted(keys) if all(s[k] == first[k] for s in full.values())}
    out = {"shared": shared, "arms": {}}
    for arm in arms:
        own = {}
        for k in sorted(keys - set(shared)):
            values = [full[(arm, seed)][k] for seed in seeds]
            own[k] = values[0] if all(v == values[0] for v in values) else values
        out["arms"][arm] = own
    return out


def _settings_lines(settings: dict) -> list[str]:
    shared = ", ".join(f"`{k}={v}`" for k, v in settings["shared"].items()) or "none"
    lines = ["", "## Settings", "", f"Every run (besides its paths and trainer.seed): {shared}.", ""]
    lines += ["| arm | its own settings |", "|---|---|"]
    for arm, own in settings["arms"].items():
        lines.append(
            f"| {arm} | " + (", ".join(f"`{k}={v}`" for k, v in own.items()) or "(the shared ones only)") + " |"
        )
    return lines


def study_markdown(summary: dict, seeds: list[int]) -> str:
    arms = summary["arms"]
    lines = [
        "# FIRE-VLA study",
        "",
        f"Training seeds {', '.join(map(str, seeds))} (trainer.seed: prompt order and rollout sampling); one "
        "dataset, one SFT checkpoint and one evaluation seed for every run. Mean +- across-seed std.",
        "",
        "| arm | what | " + " | ".join(METRICS[m][0] for m in METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    for arm, values in arms.items():
        lines.append(
            f"| {arm} | {ARMS[arm][0]} | "
            + " | ".join(f"{values[m]['mean']:.4f} +- {values[m]['std']:.4f}" for m in METRICS)
            + " |"
        )
    base = summary["baseline"]
    if summary["minus_baseline"]:
        lines += [
            "",
            f"## Arm minus {base}, per seed and pooled (mean +- across-seed std of the differences)",
            "",
            "| arm | seed | " + " | ".join(METRICS[m][0] for m in METRICS) + " |",
            "|---|---|" + "---|" * len(METRICS),
        ]
        for arm, diff in summary["minus_baseline"].items():
            for seed in diff[next(iter(METRICS))]["per_seed"]:
                lines.append(
                    f"| {arm} | {seed} | " + " | ".join(f"{diff[m]['per_seed'][seed]:+.4f}" for m in METRICS) + " |"
                )
            lines.append(
                f"| {arm} | pooled | "
                + " | ".join(f"{diff[m]['pooled']:+.4f} +- {diff[m]['std']:.4f}" for m in METRICS)
                + " |"
            )
        lines += [
            "",
            "Lower is better for L2, CVaR and the severe rate; higher for reward. With a handful of seeds "
            "a pooled difference smaller than its spread is no evidence either way.",
        ]
    if "settings" in summary:
        lines += _settings_lines(summary["settings"])
    return "\n".join(lines) + "\n"


def run_study(overrides: list[str]) -> dict:
    cfg = compose_config(overrides)
    exit_on_invalid(cfg)
    root, seeds, arms = Path(cfg.run_dir), list(cfg.study.seeds), list(cfg.study.arms)
    unknown = [a for a in arms if a not in ARMS]
    if unknown or not arms or len(set(arms)) < len(arms):
        raise SystemExit(f"config error: study.arms: expected distinct names among {', '.join(ARMS)}, got {arms}")
    if not seeds or len(set(seeds)) < len(seeds):
        raise SystemExit(f"config error: study.seeds: expected distinct training seeds, got {seeds}")
    for arm in arms:  # every run's config checked before anything starts
        for seed in seeds:
            exit_on_invalid(compose_config(run_overrides(root, arm, seed, overrides)))
    shared = [o for o in overrides if not o.lstrip("+~").startswith("study.")]
    _stage("SFT (the common initial checkpoint)", "recipe.fire_vla", ["stage=sft", *shared])
    per_run: dict[str, dict[int, dict]] = {}
    for seed in seeds:
        for arm in arms:
            args = run_overrides(root, arm, seed, overrides)
            run = run_dir_of(root, arm, seed)
            name = "grpo" if arm == "grpo" else "fire"
            if name == "grpo":
                _stage(f"{arm}, seed {seed}", "recipe.fire_vla", args)
            else:
                if arm == "frozen_teacher" and "fire" in arms:
                    reuse_round_one(root, seed)
                _stage(f"{arm}, seed {seed}: {cfg.rounds} rounds", "recipe.fire_vla.rounds", args)
            records = RunLayout(run).eval_records(name, "evaluation")
            if not sidecar(records, "summary").exists():
                _stage(
                    f"evaluate {arm}, seed {seed}",
                    "recipe.fire_vla",
                    ["stage=eval", f"eval.name={name}", "eval.split=evaluation", *args],
                )
            rows = [json.loads(line) for line in records.read_text().splitlines() if line.strip()]
            per_run.setdefault(arm, {})[seed] = run_metrics(rows, cfg.task.severe_threshold)
    summary = summarize(per_run)
    summary.update(seeds=seeds, per_run={a: {str(k): v for k, v in s.items()} for a, s in per_run.items()})
    summary["settings"] = arm_settings(root, arms, seeds)
    out = root / "study"
    atomic_write_json(out / "study.json", summary)
    atomic_write_text(out / "study.md", study_markdown(summary, seeds))
    print(f"\nstudy: {out / 'study.md'} (and study.json)")
    return summary


def main(argv: list[str] | None = None) -> None:
    controller_main(run_study, argv, __doc__)


if __name__ == "__main__":
    main()
