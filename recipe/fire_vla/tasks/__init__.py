"""VLA tasks: what the recipe needs to know about one task, selected by ``task=<name>``.

A task is the code that turns its samples into model inputs and targets (dataset generator, record
schema, student/teacher prompts, SFT target, tokenizer corpus, report wording) plus the settings in
``conf/task/<name>.yaml`` (answer shape, reward name, metric horizons, report scale). Everything
after the answer text -- reward hook, router, PSD, losses, rounds, evaluation statistics, report --
is shared and reads only those settings. A task plugs in by registering a factory in :data:`TASKS`
and, if it scores answers its own way, a reward in ``fire_plugin.reward.REWARDS``; nothing in the
plugin or the trainer names a task.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, is_dataclass
from typing import Any

from fire_plugin.registry import Registry

from ..config import TaskConfig
from ..data.records import RecordSchema
from ..saved_config import run_config


@dataclass(frozen=True)
class Task:
    """One task's code and settings (``settings`` = the resolved ``task`` config section)."""

    settings: TaskConfig
    schema: RecordSchema  # record rows: future [num_points, dim], history keys
    write_synthetic: Callable[[Any, str], dict]  # (JobConfig, out dir) -> summary; writes
    # records.jsonl + images/ + splits.json
    student_context: Callable[[Any], list]  # sample -> chat messages c^S (Eq. 5)
    teacher_context: Callable[[Any, list], list]  # (sample, student messages) -> c^T (Eq. 5)
    sft_target: Callable[[Any], str]  # sample -> reasoning + <answer>...</answer>
    text_corpus: Callable[[Iterable[Any]], Iterable[str]]  # samples -> texts for the tiny tokenizer
    # report wording
    frame_text: str  # what the coordinates are, the waypoint spacing
    reward_text: str  # what the reward is
    agent: str = "ego"  # who "stays put" under the all-zero fallback

    @property
    def name(self) -> str:
        return self.settings.name

    @property
    def reward(self) -> str:
        """The score function's name in ``fire_plugin.reward.REWARDS`` (the task's module registered
        it on import, which :func:`make_task` does)."""
        return self.settings.reward

    @property
    def num_points(self) -> int:
        return self.settings.num_points

    @property
    def dim(self) -> int:
        return self.settings.dim

    @property
    def horizons(self) -> dict[str, int]:
        return dict(self.settings.horizons)

    @property
    def point_text(self) -> str:
        """``(x, y) pairs`` / ``(x, y, z) points``: the answer's tuples, for the report."""
        return f"({', '.join(self.schema.coords)}) " + ("pairs" if self.dim == 2 else "points")


#: Task factories by name: ``factory(settings: TaskConfig) -> Task``; a factory refuses settings its data
#: cannot meet (e.g. a point count its records do not have) with one ValueError.
TASKS: Registry[Callable[[TaskConfig], Task]] = Registry("task")


#: The tasks shipped here, each a module of this package that registers itself (and its reward).
BUILT_IN = ("driving", "reaching")


def _import_task_module(name: str) -> None:
    module = f"{__name__}.{name}"
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name != module:
            raise


def _factory(name: str) -> Callable[[TaskConfig], Task]:
    """``TASKS[name]``, importing module ``recipe.fire_vla.tasks.<name>`` first (it registers the task
    and its reward), so a new task is one new file plus its conf/task yaml. An unknown name loads the
    built-in tasks first, so the error lists them."""
    if name not in TASKS:
        _import_task_module(name)
    if name not in TASKS:
        for built_in in BUILT_IN:
            _import_task_module(built_in)
    return TASKS.get(name)


def make_task(settings: TaskConfig | Mapping | None = None) -> Task:
    """The task for a ``task`` config section (a mapping's missing keys: the driving defaults of TaskConfig)."""
    given = asdict(settings) if is_dataclass(settings) else dict(settings or {})
    full = TaskConfig(**{**asdict(TaskConfig()), **given})
    task = _factory(full.name)(full)
    if (task.schema.num_points, task.schema.dim) != (task.num_points, task.dim):
        raise ValueError(
            f"task {task.name!r}: records hold {task.schema.num_points} x {task.schema.dim} "
            f"waypoints but task.num_points={task.num_points}, task.dim={task.dim}"
        )
    if not task.horizons:
        raise ValueError(f"task.horizons: task {task.name!r} names no metric horizon")
    for name, index in task.horizons.items():
        if not 0 <= int(index) < task.num_points:
            raise ValueError(f"task.horizons: {name!r} is waypoint index {index}, outside 0..{task.num_points - 1}")
    return task


def task_of_run(run_dir) -> Task:
    """The task a run was trained on (its resolved config, :func:`saved_config.run_config`); a run dir
    without one (records made by hand) is the default driving task."""
    return make_task(run_config(run_dir).get("task", {}))
