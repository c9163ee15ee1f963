"""The driving task (the paper's): front image + ego history -> 6 ego-frame waypoints (x, y).

Its code lives in :mod:`recipe.fire_vla.data` (records, synthetic scenes, nuScenes loader,
prompts); this module only ties it to the task registry. Reward: ``trajectory`` (Eq. 1, in the
plugin).
"""

from __future__ import annotations

from dataclasses import replace

from ..config import JobConfig, TaskConfig
from ..data import prompts
from ..data.records import DRIVING_SCHEMA
from ..data.splits import split_sizes
from . import TASKS, Task


def write_synthetic(cfg: JobConfig, out_dir: str) -> dict:
    """The synthetic driving dataset (scenes, images, splits) sized by ``cfg.data``."""
    from ..data.synthetic import SyntheticConfig, write_dataset

    d = cfg.data
    return write_dataset(
        out_dir,
        d.num_scenes,
        seed=cfg.trainer.seed,
        cfg=SyntheticConfig(samples_per_scene=d.samples_per_scene, image_size=d.image_size),
        split_sizes=split_sizes(d, cfg.rounds),
        split_seed=d.split_seed,
    )


#: L2@1s, L2@2s, L2@3s: the 2nd, 4th and 6th waypoint (0.5 s apart).
HORIZONS = {"1s": 1, "2s": 3, "3s": 5}


def driving_task(settings: TaskConfig) -> Task:
    return Task(
        settings=replace(settings, horizons=dict(settings.horizons or HORIZONS)),
        schema=DRIVING_SCHEMA,
        write_synthetic=write_synthetic,
        student_context=prompts.student_context,
        teacher_context=prompts.teacher_context,
        sft_target=prompts.sft_target,
        text_corpus=prompts.text_corpus,
        frame_text="Errors are Euclidean distances in metres in the ego frame (x forward, y left) between a "
        "predicted waypoint and the true one; waypoints are 0.5 s apart.",
        reward_text="Reward is Eq. 1, 1 / (1 + mean squared waypoint distance); an invalid answer earns 0.",
        agent="ego",
    )


TASKS.register("driving", driving_task)
