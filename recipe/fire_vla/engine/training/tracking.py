"""A job's metrics: ``metrics.jsonl`` and the experiment trackers of ``trainer.logger``.

``metrics.jsonl`` (one strict-JSON line per step) is always written: the report, the teacher probe
and resumes read it. ``trainer.logger`` takes verl's tracker names (``config.TRACKERS``):

* ``console``: the job's progress bar with the step's reward (without it, no bar);
* ``tensorboard``: event files under ``<job>/tensorboard``;
* ``wandb``: a run under ``<job>/wandb``, offline unless ``WANDB_MODE`` says otherwise
  (``wandb sync <job>/wandb/offline-run-*`` uploads it later);
* ``mlflow``: a run in ``RUN/mlflow.db`` (SQLite, one store for the run's jobs: ``mlflow ui
  --backend-store-uri sqlite:///RUN/mlflow.db``) unless ``MLFLOW_TRACKING_URI`` names another store.

Every tracker gets the same finite numbers as ``metrics.jsonl``'s line at the same step (the
line's lists and non-finite values stay in the JSON only); wandb and MLflow also get the run's
config. No tracker sends anything anywhere by default: the libraries' error reports and usage
telemetry are off unless their own variables turn them on (docs/security.md).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ...config import JobConfig
from ...files import atomic_write_text, job_lock, json_line, read_jsonl
from ...saved_config import _flat

#: tracker -> the module it needs (console needs none)
MODULES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
INSTALL = "pip install -e '.[trackers]'"


def check_trackers(names: Sequence[str]) -> None:
    """One ValueError naming the trackers of ``trainer.logger`` whose library is not installed
    (checked at the entry, before a job has trained for hours)."""
    missing = [name for name in names if name in MODULES and importlib.util.find_spec(MODULES[name]) is None]
    if missing:
        raise ValueError(
            f"trainer.logger: {', '.join(missing)} is not installed here ({INSTALL}), "
            f"or drop it from trainer.logger={list(names)}"
        )


def scalars(metrics: dict) -> dict[str, float]:
    """The values a tracker can draw: finite ints and floats (bools as 0/1)."""
    return {key: value for key, value in metrics.items() if isinstance(value, (int, float)) and math.isfinite(value)}


class TensorBoard:
    def __init__(self, out_dir: Path, run: TrackerRun):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(out_dir / "tensorboard"))

    def log(self, values: dict, step: int) -> None:
        for key, value in values.items():
            self.writer.add_scalar(key, value, step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class Wandb:
    def __init__(self, out_dir: Path, run: TrackerRun):
        os.environ.setdefault("WANDB_ERROR_REPORTING", "false")  # wandb-core's error reports: network
        import wandb

        # offline unless the user chose a mode (WANDB_MODE=online after `wandb login`)
        mode = None if os.environ.get("WANDB_MODE") else "offline"
        self.run = wandb.init(
            project=run.project, group=run.experiment, name=run.name, dir=str(out_dir), config=run.config, mode=mode
        )

    def log(self, values: dict, step: int) -> None:
        self.run.log(values, step=step)

    def close(self) -> None:
        self.run.finish()


class Mlflow:
    #: MLflow takes at most 100 params per batch
    BATCH = 100

    def __init__(self, out_dir: Path, run: TrackerRun):
        os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")  # MLflow's usage telemetry: network
        from mlflow.entities import Param
        from mlflow.tracking import MlflowClient

        store = run.run_dir / "mlflow.db"
        uri = os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{store}"
        self.client = MlflowClient(tracking_uri=uri)
        with job_lock(store, "MLflow store writer", wait=True):  # two jobs creating the store or experiment
            experiment = self.client.get_experiment_by_name(run.project)
            experiment_id = experiment.experiment_id if experiment else self.client.create_experiment(run.project)
            self.run_id = self.client.create_run(experiment_id, run_name=run.name).info.run_id
        params = [Param(key, json.dumps(value)) for key, value in _flat(run.config).items()]
        for lo in range(0, len(params), self.BATCH):
            self.client.log_batch(self.run_id, params=params[lo : lo + self.BATCH])

    def log(self, values: dict, step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.client.log_batch(self.run_id, metrics=[Metric(k, float(v), now, step) for k, v in values.items()])

    def close(self) -> None:
        self.client.set_terminated(self.run_id)


TRACKER_CLASSES = {"tensorboard": TensorBoard, "wandb": Wandb, "mlflow": Mlflow}


@dataclass(frozen=True)
class TrackerRun:
    """Who a job is in the trackers: its run ``<experiment>/<job>`` in ``project``, the run dir that
    holds the local stores, and the run's config (wandb's config, MLflow's params)."""

    project: str = "fire_vla"
    experiment: str = "run"
    job: str = "job"
    run_dir: Path = Path(".")
    config: dict = field(default_factory=dict)

    name = property(lambda self: f"{self.experiment}/{self.job}")

    @classmethod
    def of_job(cls, cfg: JobConfig, job: str) -> TrackerRun:
        run_dir = Path(cfg.run_dir).resolve()
        return cls(cfg.trainer.project_name, cfg.trainer.experiment_name or run_dir.name, job, run_dir, asdict(cfg))


class MetricsLog:
    """``<out_dir>/metrics.jsonl``, one line per step (``step_key``: ``update``, or SFT's ``step``),
    and each step's :func:`scalars` to the trackers named in ``trackers`` as ``run``."""

    def __init__(
        self,
        out_dir: Path,
        trackers: Sequence[str] = ("tensorboard",),
        run: TrackerRun | None = None,
        step_key: str = "update",
    ):
        self.path = Path(out_dir) / "metrics.jsonl"
        self.step_key = step_key
        self.console = "console" in trackers
        self.trackers = []
        run = run or TrackerRun(run_dir=Path(out_dir).resolve())
        try:  # one at a time, so that those started are ended if a later one fails to start
            for tracker in trackers:
                if tracker in TRACKER_CLASSES:
                    self.trackers.append(TRACKER_CLASSES[tracker](Path(out_dir), run))
        except BaseException:
            self.close()
            raise

    @classmethod
    def of_job(cls, cfg: JobConfig, out_dir: Path, job: str, step_key: str = "update") -> MetricsLog:
        return cls(out_dir, cfg.trainer.logger, TrackerRun.of_job(cfg, job), step_key)

    def write(self, step: int, metrics: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json_line({self.step_key: step, **metrics}))
        values = scalars(metrics)
        for tracker in self.trackers:
            tracker.log(values, step)

    def rows(self) -> list[dict]:
        """The lines written so far (a null stays None)."""
        return read_jsonl(self.path) if self.path.exists() else []

    def close(self) -> None:
        """End each tracker's run (wandb and MLflow mark it finished); metrics.jsonl is already on disk."""
        for tracker in self.trackers:
            tracker.close()
        self.trackers = []

    def truncate_after(self, step: int) -> None:
        """Drop lines of steps a resumed run will redo (they were lost with the kill); ``-1``
        empties the log for a run that starts over. A last line cut by the kill is dropped too; when
        the checkpoint covers a step whose line is gone (the disk filled mid-line), one warning
        names the steps that keep no metrics record."""
        if not self.path.exists():
            return
        lines = [line for line in self.path.read_text().splitlines() if line.strip()]
        keep, kept = [], set()
        for n, line in enumerate(lines, start=1):
            try:
                done = json.loads(line)[self.step_key]
            except (ValueError, KeyError, TypeError):
                if n == len(lines):
                    break
                raise ValueError(f"{self.path}: line {n} is not a metrics record") from None
            if done <= step:
                keep.append(line)
                kept.add(done)
        atomic_write_text(self.path, "".join(line + "\n" for line in keep))
        if lost := sorted(set(range(step + 1)) - kept):
            key = self.step_key
            warnings.warn(
                f"{self.path}: the checkpoint covers {key}s 0-{step}, but {key}s {lost} have no "
                "metrics record (a line cut by a kill or a full disk): resuming without them",
                RuntimeWarning,
                stacklevel=2,
            )
