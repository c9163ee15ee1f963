"""A job's saved config (``config.json``) and what reads it back: the resume check (a resumed job
continues the run it resumes), a run's settings for the read stages, and the config of a
``stage=eval | calibrate | report`` command built on them (the schema itself: :mod:`.config`).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from omegaconf import OmegaConf

from .config import JobConfig, as_config, compose_config
from .layout import RunLayout


def save_config(cfg: JobConfig, out_dir: Path) -> None:
    """``out_dir/config.json``: the job's resolved config, re-loadable by :func:`as_config`."""
    from .files import atomic_write_json

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(out_dir) / "config.json", asdict(cfg))


#: Settings a resumed job may change: where it runs and how it is watched, saved and evaluated,
#: none of which changes what it trains (the rest, seeds and learning rates included, must match).
RESUMABLE_KEYS = (
    "run_dir",
    "stage",
    "trainer.resume",
    "trainer.worker_timeout_s",
    "trainer.save_every",
    "trainer.keep_checkpoints",
    "trainer.object_store_mb",
    "trainer.ray_address",
    "trainer.logger",
    "trainer.project_name",
    "trainer.experiment_name",
)
RESUMABLE_SECTIONS = ("eval.", "study.", "pretrain.")

#: Settings the SFT stage never reads (the RL jobs' and the controllers'): a finished SFT checkpoint
#: is the same SFT whatever they are (a study or an RL launch with another optim.lr reuses it).
NOT_SFT = (
    *("algorithm.", "rounds", "init_checkpoint", "optim.lr", "optim.warmup_ratio", "optim.schedule", "optim.betas"),
    *("rollout.temperature", "rollout.top_p", "rollout.backend", "rollout.gpu_memory_utilization"),
    *("rollout.enforce_eager", "rollout.batch_size", "rollout.eval_single_temperature", "rollout.eval_group_size"),
    *("trainer.prompts_per_update", "trainer.updates", "trainer.micro_batch_size", "trainer.world_size"),
    *("trainer.gradient_checkpointing", "trainer.teacher_probe_prompts", "round"),
)
#: Settings the GRPO baseline never reads (FIRE-VLA's route, PSD and teacher; the round count).
NOT_GRPO = (
    *("algorithm.route", "algorithm.route_quantile", "algorithm.route_min_valid", "algorithm.top_k"),
    *("algorithm.jsd_beta", "algorithm.jsd_cap", "algorithm.psd_lambda", "algorithm.teacher_context"),
    *("algorithm.teacher_promotion", "trainer.teacher_probe_prompts", "rounds", "round"),
)


def not_read_by(cfg: JobConfig) -> tuple:
    """The settings the job of ``cfg`` never reads (its resume and finished checks ignore them): SFT's
    :data:`NOT_SFT`, GRPO's :data:`NOT_GRPO`; round 1 ignores teacher promotion (its teacher is its
    start model either way)."""
    if cfg.stage == "sft":
        return NOT_SFT
    if cfg.algorithm.name == "grpo":
        return NOT_GRPO
    return ("algorithm.teacher_promotion",) if (cfg.round or 1) == 1 else ()


def resume_differences(saved: dict, cfg: JobConfig, ignore: tuple = ()) -> tuple[dict, dict]:
    """``(refused, recorded)``: the settings in which ``cfg`` differs from the ``saved`` config of
    the job it resumes (``config.json``), each ``key: (saved, now)``. ``recorded`` holds those of
    :data:`RESUMABLE_KEYS` / :data:`RESUMABLE_SECTIONS`; a key the saved config lacks (a knob added
    since) counts as the schema's default, one it has that was removed since is dropped. Keys in
    ``ignore`` (a name, or a section ending in ".") are not the job's and count as neither."""
    before = _flat(asdict(as_config(current_keys(saved))))
    now = _flat(asdict(cfg))
    refused, recorded = {}, {}
    for key in sorted(now):
        if any(key == p or (p.endswith(".") and key.startswith(p)) for p in ignore):
            continue
        if before.get(key) != now[key]:
            resumable = key in RESUMABLE_KEYS or key.startswith(RESUMABLE_SECTIONS)
            (recorded if resumable else refused)[key] = (before.get(key), now[key])
    return refused, recorded


def check_resume(
    config_path, cfg: JobConfig, where: str, run: str = "the run it would resume", ignore: tuple = ()
) -> dict:
    """One ValueError naming every refused difference (:func:`resume_differences`) between the job
    being resumed (or a finished job rerun: ``run`` says which) and ``config_path``; returns the
    recorded ones. Nothing to compare: ``{}``."""
    path = Path(config_path)
    if not path.exists():
        return {}
    refused, recorded = resume_differences(json.loads(path.read_text()), cfg, ignore)
    if refused:
        changes = ", ".join(f"{key} {old!r} -> {new!r}" for key, (old, new) in refused.items())
        raise ValueError(
            f"{where}: these settings differ from {run} ({path}): {changes}; "
            "rerun with the run's settings, or with trainer.resume=never to start it over"
        )
    return recorded


#: Beside a job's config.json: what each resume, or rerun of the finished job, changed of the
#: settings that cannot change what it trains (:data:`RESUMABLE_KEYS`), in order.
RESUMES_FILE = "resumes.json"


def record_changes(out_dir, entry: dict) -> None:
    """Append ``entry`` (``{"checkpoint" | "finished": ..., "changed": {...}}``) to ``RESUMES_FILE``."""
    from .files import atomic_write_json, read_json

    path = Path(out_dir) / RESUMES_FILE
    atomic_write_json(path, [*(read_json(path) if path.exists() else []), entry])


def finished_job(out_dir, cfg: JobConfig, summary: dict | None, name: str, ignore: tuple = ()) -> dict | None:
    """A finished job (``summary``: its trusted done.json, or None) rerun with ``cfg``: its summary when
    ``cfg`` runs the same experiment (watch-only changes recorded), one ValueError naming each key that
    changes it, or None to train it again (``trainer.resume=never``: start over) or when unfinished."""
    if summary is None or cfg.trainer.resume == "never":
        return None
    where = f"{name}: already finished"
    changed = check_resume(Path(out_dir) / "config.json", cfg, where, "the run it finished", ignore)
    if changed:
        record_changes(out_dir, {"finished": True, "changed": changed})
    print(
        f"{name}: already finished ({Path(out_dir) / 'done.json'} matches its model); nothing to do, its "
        f"config.json is the one it ran with" + (f" (changed {', '.join(changed)}: recorded)" if changed else ""),
        flush=True,
    )
    return summary


def run_config(run_dir) -> dict:
    """The resolved config a run's jobs were launched with (``{}`` when none is there): the SFT
    stage's, else the GRPO job's, else round 1's (a run started from ``init_checkpoint`` has no
    SFT stage). Evaluation, calibration and the report read the task and dataset from it."""
    for job in RunLayout(run_dir).config_jobs:
        path = job / "config.json"
        if path.exists():
            return json.loads(path.read_text())
    return {}


#: Keys that runs saved before they were removed from the schema (dead knobs): dropped on re-load.
REMOVED_KEYS = {"model": ("dtype",), "data": ("eval_samples",), "trainer": ("log_every",)}


def current_keys(saved: dict) -> dict:
    """A saved config less the keys of :data:`REMOVED_KEYS` and its ``stage`` (the command names its own)."""
    saved = {k: v for k, v in saved.items() if k != "stage"}
    for section, keys in REMOVED_KEYS.items():
        if isinstance(saved.get(section), dict):
            saved[section] = {k: v for k, v in saved[section].items() if k not in keys}
    return saved


def saved_run_config(run_dir) -> dict:
    """:func:`run_config` through :func:`current_keys`."""
    return current_keys(run_config(run_dir))


def load_run_config(run_dir) -> JobConfig:
    """:func:`run_config` through the schema: the run's settings, the schema's defaults where it
    saved none (or no config at all)."""
    return as_config(saved_run_config(run_dir))


def flat_settings(saved: dict) -> dict:
    """A saved config as flat ``{dotted key: value}``, through the schema (defaults where it saved none)."""
    return _flat(asdict(as_config(current_keys(saved))))


def non_default_settings(saved: dict) -> dict:
    """:func:`flat_settings` less the values equal to the schema's defaults."""
    from .config import JobConfig

    default = _flat(asdict(JobConfig()))
    return {k: v for k, v in flat_settings(saved).items() if default.get(k) != v}


#: The stages that read a finished run instead of training one.
EVAL_STAGES = ("eval", "calibrate", "report")


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value and key != "horizons":  # horizons: one dict-valued knob
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _nested(flat: dict) -> dict:
    out: dict = {}
    for key, value in flat.items():
        *sections, leaf = key.split(".")
        node = out
        for section in sections:
            node = node.setdefault(section, {})
        node[leaf] = value
    return out


def stage_config(overrides) -> tuple[JobConfig, frozenset]:
    """The config of a ``stage=eval | calibrate | report`` command: the run's saved settings
    (:func:`run_config` of ``run_dir``), then every key this command sets (named in an override,
    or changed by a group such as ``preset=smoke``) on top, then the schema's defaults. Also
    returns the dotted keys that the run or the command set (the rest are defaults)."""
    overrides = list(overrides)
    composed = _flat(OmegaConf.to_container(compose_config(overrides), resolve=True))
    defaults = _flat(OmegaConf.to_container(compose_config([]), resolve=True))
    named = {o.split("=", 1)[0].lstrip("+~") for o in overrides if "=" in o}
    command = {
        k: v
        for k, v in composed.items()
        if k in named or any(k.startswith(n + ".") for n in named) or v != defaults.get(k)
    }
    saved = _flat(saved_run_config(composed["run_dir"]))
    # run_dir is where the command points, even if the run was trained under another path
    merged = {**saved, **command, "run_dir": composed["run_dir"]}
    return as_config(_nested(merged)), frozenset(saved) | frozenset(command)
