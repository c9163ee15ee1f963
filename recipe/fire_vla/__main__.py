"""Hydra entry, one grammar for every stage: ``python -m recipe.fire_vla [stage=...] key=value ...``
(or the ``fire-vla`` command, the same function).

Training (the config is the composed one):

* ``stage=sft``                      the common initial checkpoint (run_dir/sft/model)
* ``algorithm=grpo``                 the standard GRPO baseline (run_dir/grpo)
* ``+round=k`` (algorithm=fire)      FIRE-VLA round k (run_dir/fire/round{k})
* ``stage=pretrain``                 the tiny base that reads its context (run_dir/pretrain/model)

Reading a run (the config is the run's saved one with the command's keys on top, ``saved_config.stage_config``):

* ``stage=eval eval.name=sft eval.split=calibration``   per-sample records of one checkpoint (run_dir/eval/)
* ``stage=calibrate``                the frozen detector from the SFT calibration records
* ``stage=report``                   the report (run_dir/report/)
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from .config import CONF_DIR, JobConfig, as_config, compose_config, register_configs
from .saved_config import EVAL_STAGES, stage_config

register_configs()


def command_config(cfg: DictConfig, overrides) -> tuple[JobConfig, frozenset]:
    """The config a command runs with: the composed ``cfg`` for training; for ``stage=eval |
    calibrate | report`` the run's saved settings with ``overrides`` (the command line) on top, and
    the keys that the run or the command set (:func:`saved_config.stage_config`)."""
    c = as_config(cfg)
    return stage_config(overrides) if c.stage in EVAL_STAGES else (c, frozenset())


def run(c: JobConfig, given: frozenset = frozenset()) -> dict:
    if c.stage == "pretrain":
        return pretrain(c)
    return read_run(c, given) if c.stage in EVAL_STAGES else train(c)


def pretrain(c: JobConfig) -> dict:
    """``stage=pretrain``: one process, no Ray (engine/training/pretrain.py), into RUN/pretrain."""
    from .engine.training.pretrain import run_pretrain
    from .files import job_lock

    out = Path(c.run_dir) / "pretrain"
    with job_lock(out, "pretrain stage"):
        return run_pretrain(c, out)


def train(c: JobConfig) -> dict:
    """A training command: the whole stage is :func:`pipeline.train_stage` (entered once), inside
    the job's Ray cluster, started before the engine's imports so that its workers import the
    engine while this process does (``engine/workers/cluster.py``)."""
    from .engine.workers.cluster import job_cluster

    with job_cluster(c):
        from .pipeline import train_stage

        return train_stage(c)


def read_run(c: JobConfig, given: frozenset = frozenset()) -> dict:
    from .files import job_lock

    if c.stage == "eval":  # each evaluation file is locked where it is written (evaluate_checkpoint)
        from .evaluation.evaluate import run_eval

        return run_eval(c, given)
    run = Path(c.run_dir)
    if c.stage == "calibrate":
        from .evaluation.calibrate import run_calibrate

        with job_lock(run / "eval" / "detector.json", "calibrate stage"):
            return run_calibrate(c)
    from .evaluation.report import run_report

    with job_lock(run / "report", "report stage"):
        return run_report(c)


def run_command(overrides) -> dict:
    """``python -m recipe.fire_vla OVERRIDES`` in this process (tests, scripts): composed, checked
    and run as the command line does (one ValueError for a bad value), without Hydra's job dir."""
    from .validation import validate_config

    cfg = compose_config(list(overrides))
    validate_config(cfg)
    c, given = command_config(cfg, list(overrides))
    validate_config(c)
    return run(c, given)


def stopped_text(stage: str) -> str:
    """What a stopped stage left, for its one line."""
    if stage == "eval":  # evaluate.py appends each finished batch to <split>.jsonl.partial
        return "the evaluation's finished batches are kept (.partial); the same command resumes after them"
    if stage in EVAL_STAGES:  # written whole or not at all (calibrate: one file; report: one set)
        return f"the {stage} stage left its previous output as it was; the same command writes it again"
    if stage == "pretrain":
        return "finished checkpoints intact; the same command resumes from the last one"
    return "workers and Ray shut down, finished files intact; the same command resumes from the last checkpoint"


TRACEBACK_ENV = "FIRE_VLA_TRACEBACK"  # 1: a user error's traceback too, not only its one line


@hydra.main(config_path=str(CONF_DIR), config_name="fire_vla", version_base=None)
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from .errors import CheckpointWriteError, NonFiniteError, WorkerTimeoutError
    from .files import JobLockedError
    from .signals import install_stop_handlers
    from .validation import exit_on_invalid

    exit_on_invalid(cfg)  # before any data, model or Ray work
    c, given = command_config(cfg, HydraConfig.get().overrides.task)
    exit_on_invalid(c)  # a read stage: the run's settings with the command's on top
    install_stop_handlers()
    try:
        summary = run(c, given)
    except (JobLockedError, CheckpointWriteError, WorkerTimeoutError, NonFiniteError) as err:  # one line
        raise SystemExit(f"error: {getattr(err, 'cause', None) or err}") from None
    except (ValueError, OSError) as err:  # bad input a user can fix (data, paths, permissions): one line
        if os.environ.get(TRACEBACK_ENV) == "1":
            raise
        raise SystemExit(
            f"error: {type(err).__name__}: {getattr(err, 'cause', None) or err} ({TRACEBACK_ENV}=1 shows the traceback)"
        ) from None
    except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM, after the workers and Ray were shut down
        print(f"stopped ({err or 'SIGINT'}): {stopped_text(c.stage)}", file=sys.stderr, flush=True)
        raise SystemExit(getattr(err, "exit_code", 130)) from None
    print(json.dumps({k: v for k, v in summary.items() if k != "prompt_ids_in_order"}, indent=1, default=str))


if __name__ == "__main__":
    main()
