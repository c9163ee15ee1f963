"""The stages that feed the trainer: data, base model, SFT, jobs (the run layout: layout.py)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from .config import TINY_READER, JobConfig
from .data.records import load_records
from .data.splits import SplitManifest, round_prompts
from .engine.training.schedule import derive_seed, num_updates
from .engine.training.trainer import Job, Trainer
from .files import job_lock, read_json
from .layout import RunLayout
from .tasks import Task, make_task


def prepare_data(cfg: JobConfig, layout: RunLayout, task: Task):
    """``(records by id, manifest)`` from a dataset dir (records.jsonl + splits.json).

    ``data.name=synthetic`` generates the task's synthetic dataset under the run dir on first use;
    ``data.name=nuscenes`` reads the dir written by ``python -m recipe.fire_vla.data.nuscenes``
    (``data.root``) with images under the nuScenes dataroot (``data.image_root``).
    """
    d = cfg.data
    root, image_root = layout.dataset(d)
    if not (root / "records.jsonl").exists():
        if d.name != "synthetic":
            raise FileNotFoundError(
                f"data.root: no records.jsonl in {root}; for nuScenes run "
                "`python -m recipe.fire_vla.data.nuscenes data.image_root=D data.root=DIR` "
                "and train with the same data.root=DIR data.image_root=D"
            )
        with job_lock(root, "dataset writer", wait=True):  # two jobs starting at once: one writes it
            if not (root / "records.jsonl").exists():
                summary = task.write_synthetic(cfg, str(root))
                print(
                    f"synthetic {task.name} dataset: {summary['samples']} samples in {summary['scenes']} "
                    f"scenes -> {root}"
                )
    records = load_records(str(root / "records.jsonl"), image_root, schema=task.schema)
    manifest = SplitManifest.load(str(root / "splits.json"))
    return {r.sample_id: r for r in records}, manifest


def prepare_base_model(cfg: JobConfig, layout: RunLayout, task: Task, records: dict) -> str:
    """HF dir of the model SFT starts from: ``model.path``, the shipped tiny reader, or the tiny
    random model built here (``model.tiny_base``)."""
    m = cfg.model
    if m.path:
        return m.path
    if m.name != "tiny":
        raise ValueError(f"model.path: required for model.name={m.name} (a local HF directory)")
    if m.tiny_base == "reader":
        return str(TINY_READER)
    from .engine.models.tiny_model import build_tiny_model_of

    with job_lock(layout.base_model, "base-model writer", wait=True):
        if not (layout.base_model / "config.json").exists():
            build_tiny_model_of(layout.base_model, task.text_corpus(records.values()), m)
    return str(layout.base_model)


def run_sft_stage(cfg: JobConfig, layout: RunLayout, task: Task, data: tuple | None = None) -> dict:
    """The SFT stage on ``data`` (:func:`prepare_data`'s pair; prepared here when not given)."""
    from .engine.training.sft import run_sft

    records, manifest = data or prepare_data(cfg, layout, task)
    base = prepare_base_model(cfg, layout, task, records)
    train = [records[i] for i in manifest.samples("sft_train")]
    held_out = [records[i] for i in manifest.samples("calibration")]
    return run_sft(cfg, task, base, layout.sft, train, held_out)


def _given_start(cfg: JobConfig) -> str | None:
    """``init_checkpoint`` (it must be an HF directory), or None to follow the run dir's convention."""
    given = cfg.init_checkpoint
    if given and not (Path(given) / "config.json").exists():
        raise FileNotFoundError(f"init_checkpoint: no HF model directory (config.json) at {given}")
    return given or None


def starts_from_missing_sft(cfg: JobConfig, layout: RunLayout) -> bool:
    """Whether this RL job starts from the run's SFT checkpoint (GRPO or round 1 without
    ``init_checkpoint``) and that checkpoint is not there yet: the entry then runs the SFT stage first."""
    from_sft = cfg.algorithm.name == "grpo" or cfg.round <= 1
    return from_sft and not cfg.init_checkpoint and not (layout.merged(layout.sft) / "config.json").exists()


def _sft_model(cfg: JobConfig, layout: RunLayout) -> str:
    """The common initial checkpoint: ``init_checkpoint``, else the run's SFT stage output, which
    must exist (the SFT stage is its own stage, run first by the entry, ``__main__.run``)."""
    given = _given_start(cfg)
    if given:
        return given
    path = layout.merged(layout.sft)
    if not (path / "config.json").exists():
        raise FileNotFoundError(
            f"no SFT checkpoint at {path}: run `python -m recipe.fire_vla stage=sft "
            f"run_dir={cfg.run_dir}` first (with this job's task, data and model overrides), "
            "or name a start with init_checkpoint=DIR"
        )
    return str(path)


def _first_teacher(layout: RunLayout) -> str:
    """Round 1's teacher (its start: the SFT model, wherever it came from), read from round 1's
    ``done.json``: the teacher every round keeps under ``algorithm.teacher_promotion=false``."""
    done = layout.fire_round(1) / "done.json"
    teacher = read_json(done).get("teacher_path") if done.exists() else None
    if not teacher or not (Path(teacher) / "config.json").exists():
        raise FileNotFoundError(
            f"algorithm.teacher_promotion=false keeps round 1's teacher, but {done} names "
            "no teacher model that is still there (run round 1 first)"
        )
    return teacher


def rl_prompt_ids(cfg: JobConfig, manifest: SplitManifest) -> list:
    """The prompts an RL job trains on: every RL prompt for GRPO, round k's subset for FIRE-VLA."""
    if cfg.algorithm.name == "grpo":
        return manifest.samples("rl_prompts")
    return round_prompts(manifest, cfg.round or 1, cfg.rounds)


def rl_job(cfg: JobConfig, layout: RunLayout, task: Task, data: tuple | None = None) -> Job:
    """The GRPO baseline (all RL prompts, one shuffle) or FIRE-VLA round k (its prompt subset,
    starting from round k-1's merged weights with a teacher frozen from the same weights), on
    ``data`` (:func:`prepare_data`'s pair; prepared here when not given)."""
    k = cfg.round or (1 if cfg.algorithm.name == "fire" else 0)
    if cfg.algorithm.name == "grpo":
        if cfg.round:
            raise ValueError("algorithm=grpo runs continuously; drop `+round=` (App. B: one 150-update run)")
        init = _sft_model(cfg, layout)
    elif k == 1:
        init = _sft_model(cfg, layout)
    else:
        init = _given_start(cfg) or str(layout.merged(layout.fire_round(k - 1)))
        if not (Path(init) / "config.json").exists():
            partial = " (the model dir is there without it)" if Path(init).is_dir() else ""
            raise FileNotFoundError(
                f"round {k} starts from round {k - 1}'s merged checkpoint, but {Path(init) / 'config.json'} "
                f"is missing{partial}: run round {k - 1} (again), or name a start with init_checkpoint=DIR"
            )
    records, manifest = data or prepare_data(cfg, layout, task)
    if cfg.algorithm.name == "grpo":
        ids = rl_prompt_ids(cfg, manifest)
        return Job(
            name="grpo",
            out_dir=layout.grpo,
            task=task,
            samples=[records[i] for i in ids],
            init_path=init,
            teacher_path=None,
            shuffle_seed=cfg.trainer.seed,
            provenance={"algorithm": "grpo", "task": task.name},
        )
    # Round-start teacher: the frozen copy of the same weights the student starts from (teacher
    # promotion, the paper's); algorithm.teacher_promotion=false keeps every round's teacher at SFT.
    teacher = init if cfg.algorithm.teacher_promotion or k == 1 else _first_teacher(layout)
    ids = rl_prompt_ids(cfg, manifest)
    return Job(
        name=f"fire/round{k}",
        out_dir=layout.fire_round(k),
        task=task,
        samples=[records[i] for i in ids],
        init_path=init,
        teacher_path=teacher,
        shuffle_seed=derive_seed(cfg.trainer.seed, offset=k),
        provenance={"algorithm": "fire", "round": k, "task": task.name, "teacher_path": teacher},
    )


def train_stage(c: JobConfig) -> dict:
    """``stage=sft``, ``algorithm=grpo`` or ``+round=k``: the task and the data built once per launch,
    under the job's lock (one job per job dir, taken before anything is written). An update count
    the data cannot fill is refused before anything trains; an RL job on an empty run dir runs the
    SFT stage first, as its own stage with its own config and lock."""
    layout, task = RunLayout(c.run_dir), make_task(c.task)
    with job_lock(layout.job(c), f"{c.stage} job"):
        data = prepare_data(c, layout, task)
        if c.stage == "sft":
            return run_sft_stage(c, layout, task, data)  # each stage writes its config.json when it starts training
        num_updates(c.trainer, len(rl_prompt_ids(c, data[1])))
        if starts_from_missing_sft(c, layout):
            print(f"no SFT checkpoint at {layout.merged(layout.sft)}: running the SFT stage first", flush=True)
            with job_lock(layout.sft, "sft job"):
                run_sft_stage(replace(c, stage="sft"), layout, task, data)
        return Trainer(c, rl_job(c, layout, task, data)).run()
