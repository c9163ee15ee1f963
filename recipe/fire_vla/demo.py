"""The main job end to end (``make demo``): data -> tiny model -> SFT -> GRPO baseline and
FIRE-VLA rounds -> evaluation (single-sample and G=4) -> frozen detector -> report.

``python -m recipe.fire_vla.demo [key=value ...]`` passes the Hydra overrides to every training
job (e.g. ``preset=paper model=qwen2_5_vl_3b model.path=...``). Every stage is its own process,
as at scale, and is skipped when its output is complete, so a re-run resumes where it stopped.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from .config import compose_config
from .evaluation.records import sidecar
from .layout import RunLayout
from .signals import controller_main, run_child
from .validation import exit_on_invalid


def _stage(title: str, args: list[str]) -> None:
    print(f"\n=== {title}: python -m {' '.join(args)}", flush=True)
    start = time.perf_counter()
    code = run_child([sys.executable, "-m", *args])
    if code:
        raise SystemExit(f"=== {title}: exited with status {code}")
    print(f"=== {title}: done in {time.perf_counter() - start:.0f} s", flush=True)


def answer_budget_problem(cfg) -> str | None:
    """Why the demo's evaluation cannot work with these settings, or None: a response budget
    (``rollout.max_response_tokens``) below the longest ground-truth answer leaves every candidate
    invalid, and calibration then finds no group to calibrate on. Measured at start, before any
    training, with the tokenizer the run will use (the tiny model's is built here, in seconds)."""
    import warnings

    from .config import as_config
    from .engine.models.model import load_tokenizer
    from .engine.sampling.sequences import response_budget
    from .pipeline import prepare_base_model, prepare_data
    from .tasks import make_task

    c = as_config(cfg)
    layout, task = RunLayout(c.run_dir), make_task(c.task)
    records, manifest = prepare_data(c, layout, task)
    tokenizer = load_tokenizer(prepare_base_model(c, layout, task, records))
    futures = [records[i].future for i in manifest.samples("calibration")]
    budget = c.rollout.max_response_tokens
    with warnings.catch_warnings():  # the measurement, not the training-time warning
        warnings.simplefilter("ignore", RuntimeWarning)
        need = response_budget(tokenizer, futures, budget, "demo")["answer_tokens"]
    if need <= budget:
        return None
    return (
        f"rollout.max_response_tokens={budget} cannot hold an answer: the longest calibration answer takes "
        f"{need} tokens with this run's tokenizer, so every evaluated candidate would be invalid and the "
        f"frozen detector could not be calibrated. Pass rollout.max_response_tokens={need} or more (the "
        "smoke preset's budget is for the tests' training steps only; the demo's preset=demo holds answers)"
    )


def run_demo(overrides: list[str]) -> Path:
    cfg = compose_config(overrides)
    exit_on_invalid(cfg)
    problem = answer_budget_problem(cfg)
    if problem:
        raise SystemExit(f"demo: {problem}")
    layout = RunLayout(cfg.run_dir)
    _stage("SFT (common initial checkpoint)", ["recipe.fire_vla", "stage=sft", *overrides])
    _stage("standard GRPO baseline", ["recipe.fire_vla", "algorithm=grpo", *overrides])
    _stage(f"FIRE-VLA, {cfg.rounds} self-evolution rounds", ["recipe.fire_vla.rounds", *overrides])
    evals = [("sft", "calibration")] + [(name, "evaluation") for name in ("sft", "grpo", "fire")]
    for name, split in evals:
        if not sidecar(layout.eval_records(name, split), "summary").exists():
            _stage(
                f"evaluate {name} on {split}",
                ["recipe.fire_vla", "stage=eval", f"eval.name={name}", f"eval.split={split}", *overrides],
            )
        if split == "calibration" and not layout.detector.exists():
            _stage(
                "calibrate the frozen detector on SFT G=4 records", ["recipe.fire_vla", "stage=calibrate", *overrides]
            )
    _stage("report", ["recipe.fire_vla", "stage=report", *overrides])
    report = layout.report / "report.md"
    print(f"\nreport: {report} (and report.html)")
    return report


def main(argv: list[str] | None = None) -> None:
    controller_main(run_demo, argv)


if __name__ == "__main__":
    main()
