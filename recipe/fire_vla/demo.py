"""The main job end to end (``make demo``): data -> tiny model -> SFT -> GRPO baseline and
FIRE-VLA rounds -> evaluation (single-sample and G=4) -> frozen detector -> report.

``python -m recipe.fire_vla.demo [key=value ...]`` passes the Hydra overrides to every training
job (e.g. ``preset=paper model=qwen2_5_vl_3b model.path=...``). Every stage is its own process,
as at scale, and is skipped when its output is complete, so a re-run resumes where it stopped.
After the SFT stage the rest is a graph: the GRPO baseline and the FIRE-VLA rounds start from the
SFT checkpoint, each evaluation waits only for the training stage of its checkpoint, the
calibration for the SFT calibration records; on a CPU its independent stages run side by side
(:func:`stage_width`), on a GPU one at a time.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from .config import compose_config
from .engine.checkpoints import weights
from .evaluation.records import sidecar
from .layout import RunLayout
from .signals import Child, controller_main, run_child, run_children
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


CALIBRATE = "calibrate the frozen detector on SFT G=4 records"
#: the training stage each method's checkpoint comes from (the SFT stage runs before all of them)
TRAINING = {"grpo": "standard GRPO baseline", "fire": "FIRE-VLA self-evolution rounds"}


def training_stages(layout: RunLayout, rounds: int, overrides: list[str]) -> list[Child]:
    """The training stages still to run after SFT: the GRPO baseline and the FIRE-VLA round
    controller, each unless its output is complete (its ``done.json`` matches its merged model) and
    was trained with these settings (one that differs is refused naming it: ``finished_launch``).
    They are independent of each other: both start from the SFT checkpoint."""
    from .rounds import round_command

    py = [sys.executable, "-m"]
    rounds_jobs = [
        (layout.fire_round(k), round_command(k, rounds, overrides)[3:], f"round {k}") for k in range(1, rounds + 1)
    ]
    jobs = [
        (
            TRAINING["grpo"],
            [(layout.grpo, ["algorithm=grpo", *overrides], "grpo")],
            ["recipe.fire_vla", "algorithm=grpo"],
            layout.grpo / "job.log",
        ),
        (TRAINING["fire"], rounds_jobs, ["recipe.fire_vla.rounds"], layout.rounds_file.with_name("rounds.log")),
    ]
    return [
        Child(title, [*py, *args, *overrides], log)
        for title, outs, args, log in jobs
        if not all(finished_launch(out, launch, name) for out, launch, name in outs)
    ]


def finished_launch(out: Path, launch: list[str], name: str) -> bool:
    """Whether the job in ``out`` finished as ``launch`` (its overrides) would train it; a finished
    one whose settings differ is one ValueError naming each key (``saved_config.finished_job``)."""
    from .config import as_config
    from .saved_config import finished_job, not_read_by

    done = weights.trusted_summary(out / "done.json", out / "model", "final_weights_sha256")
    if done is None:
        return False
    cfg = as_config(compose_config(launch))
    return finished_job(out, cfg, done, name, not_read_by(cfg)) is not None


def evaluation_stages(layout: RunLayout, overrides: list[str]) -> list[Child]:
    """The evaluations still to run (those without a summary), each after the training stage of its
    checkpoint, and the detector's calibration, which needs the SFT calibration records; each writes
    its output to a log beside its records."""
    py = [sys.executable, "-m", "recipe.fire_vla"]
    stages = []
    for name, split in [("sft", "calibration")] + [(name, "evaluation") for name in ("sft", "grpo", "fire")]:
        records = layout.eval_records(name, split)
        if not sidecar(records, "summary").exists():
            cmd = [*py, "stage=eval", f"eval.name={name}", f"eval.split={split}", *overrides]
            stages.append(Child(f"evaluate {name} on {split}", cmd, records.with_suffix(".log"), TRAINING.get(name)))
    if not layout.detector.exists():
        cmd = [*py, "stage=calibrate", *overrides]
        stages.insert(
            1, Child(CALIBRATE, cmd, layout.detector.with_suffix(".log"), after="evaluate sft on calibration")
        )
    return stages


def stage_width(cfg, ready: int) -> tuple[int, int | None]:
    """How many stages run at once, when ``ready`` of them could start together, and the torch
    threads each gets. On CPU they share the cores, one thread each here: a decode (an evaluation,
    an RL job's rollouts) is bound by PyTorch's per-op cost more than by arithmetic, so two
    one-thread evaluations side by side took 30 s where one after the other at two threads took
    45 s (2026-12-23, 2 cores, the same records), and the GRPO baseline beside the FIRE-VLA rounds
    126 s where one after the other took 149 s (2026-12-24). On a GPU one at a time, each with the
    whole device (and the threads it would have alone: None)."""
    from .engine.workers.dist import resolve_device

    cores = os.cpu_count() or 1
    if resolve_device(cfg.trainer.device) == "cuda" or ready < 2:
        return 1, None
    width = min(ready, cores)
    return width, max(1, cores // width)


def run_demo(overrides: list[str]) -> Path:
    cfg = compose_config(overrides)
    exit_on_invalid(cfg)
    problem = answer_budget_problem(cfg)
    if problem:
        raise SystemExit(f"demo: {problem}")
    layout = RunLayout(cfg.run_dir)
    _stage("SFT (common initial checkpoint)", ["recipe.fire_vla", "stage=sft", *overrides])
    try:
        stages = training_stages(layout, cfg.rounds, overrides) + evaluation_stages(layout, overrides)
    except ValueError as err:  # a finished job trained with other settings
        raise SystemExit(f"error: {err}") from None
    titles = {s.title for s in stages}
    width, threads = stage_width(cfg, sum(s.after not in titles for s in stages))
    if width == 1:  # one at a time: each writes to this terminal, as the SFT stage does
        stages = [replace(s, log=None) for s in stages]
    start = time.perf_counter()
    status = run_children(stages, width, threads)
    print(
        f"=== training and evaluation after SFT: {len(status)} stages in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    failed = [s for s in stages if status.get(s.title, 1)]
    if failed:
        why = "; ".join(
            f"{s.title}: "
            + (f"status {status[s.title]}, output in {s.log or 'the lines above'}" if s.title in status else "not run")
            for s in failed
        )
        raise SystemExit(f"=== training and evaluation: {len(failed)} of {len(stages)} stages did not finish ({why})")
    _stage("report", ["recipe.fire_vla", "stage=report", *overrides])
    report = layout.report / "report.md"
    print(f"\nreport: {report} (and report.html)")
    return report


def main(argv: list[str] | None = None) -> None:
    controller_main(run_demo, argv, __doc__)


if __name__ == "__main__":
    main()
