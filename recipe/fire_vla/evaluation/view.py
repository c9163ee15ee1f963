"""What the read stages (eval, calibrate, report) work on: one run's config, layout and task."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config import JobConfig
from ..layout import RunLayout
from ..tasks import Task, make_task


@dataclass(frozen=True)
class RunView:
    """One run as the read stages see it (the read-side twin of the trainer's ``Job``): the config
    (:func:`saved_config.stage_config`: the run's saved settings with the command's keys on top), its
    layout and its task (built from ``config.task``: never a default the run did not name)."""

    config: JobConfig
    layout: RunLayout
    task: Task

    @classmethod
    def of(cls, cfg: JobConfig) -> RunView:
        return cls(cfg, RunLayout(cfg.run_dir), make_task(cfg.task))

    def dataset(self) -> tuple[Path, str]:
        return self.layout.dataset(self.config.data)
