"""Tabletop reaching: a second VLA task through the same plugin and recipe (``task=reaching``).

A robot arm over a table with two or three coloured blocks is told "pick up the <colour> block".
The policy sees the camera image (:mod:`.reaching_render`: top and front views of the table), the
end effector's current position and its recent motion, and answers reasoning followed by the next
``num_points`` (default 8) end-effector waypoints, 0.25 s apart, as ``(x, y, z)`` triples relative
to the current end-effector position (axes of the robot base: x forward, y left, z up, metres).

Each scene is one grasp: from its start pose the end effector moves above the named block,
descends onto its top, pauses to close the gripper and lifts it; every 0.25 s key frame becomes a
sample. Which block, where and how tall is only in the image (and its colour only in the text),
so neither alone gives the future. Scene ``i`` depends only on ``(seed, i)``.

Reward ``reaching_3d`` (registered here in ``fire_plugin.reward.REWARDS``): Eq. 1's bounded
reciprocal of the mean squared waypoint distance, in units of a 5 cm tolerance.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fire_plugin.privileged import privileged_text, student_messages, teacher_messages
from fire_plugin.reward import REWARDS, answer_l2, as_waypoints, trajectory_reward
from fire_plugin.trajectory import format_answer, format_number, parse_waypoints

from ..config import JobConfig, TaskConfig
from ..data.records import RecordSchema, Sample, write_records
from ..data.splits import make_splits, split_sizes
from . import TASKS, Task
from .reaching_render import COLOURS, Block, render_table_view

DT = 0.25  # s between key frames (and answer waypoints)
HISTORY_STEPS = 3  # past key frames per sample, plus the current one
HOVER = 0.10  # m above the block top where the descent starts
LIFT = 0.15  # m lifted after the grasp
SPEED = 0.15  # m/s mean speed of the approach
DESCEND_S, GRASP_S, LIFT_S = 1.0, 0.5, 1.0
REACH_TOLERANCE = 0.05  # m: the reward's length scale
PHASE_WORDS = {
    "approach": "move above it",
    "descend": "descend onto it",
    "grasp": "close the gripper",
    "lift": "lift it",
    "hold": "hold it up",
}


# ---- reward -------------------------------------------------------------------------------


def reaching_reward(pred: np.ndarray | None, gt: np.ndarray, tolerance: float = REACH_TOLERANCE) -> float:
    """``r = 1 / (1 + (1/T) sum_t ||p_t - p*_t||_2^2 / tolerance^2)``; 0 for an invalid answer.

    Eq. 1's form with distances measured in tolerances, so that a 5 cm miss costs what a 1 m miss
    costs in driving (a table is small); ``pred=None`` or non-finite values score 0.
    """
    # Eq. 1 itself (the plugin's trajectory_reward) on coordinates measured in tolerances.
    gt = np.asarray(gt, dtype=np.float64) / tolerance
    return trajectory_reward(None if pred is None else np.asarray(pred, dtype=np.float64) / tolerance, gt)


def reaching_score(
    data_source: str, solution_str: str, ground_truth: Any, extra_info: dict | None = None, **kwargs
) -> dict:
    """verl's custom-reward signature for ``(x, y, z)`` answers: ``{"score", "valid", "l2"}``.

    ``ground_truth`` must be ``[T, 3]`` (a ValueError names it otherwise); the answer must hold
    exactly T finite triples in one closed ``<answer>`` span (the plugin's parsing rules).
    """
    gt = as_waypoints(ground_truth, dim=3)
    pred = parse_waypoints(solution_str, num_points=gt.shape[0], dim=3)
    l2 = answer_l2(pred, gt)
    if math.isnan(l2):
        pred = None  # an error that overflows is an invalid answer, as in compute_score
    return {"score": reaching_reward(pred, gt), "valid": pred is not None, "l2": l2}


REWARDS.register("reaching_3d", reaching_score)


# ---- scenes -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReachingConfig:
    samples_per_scene: int = 8
    image_size: int = 112
    num_points: int = 8

    @property
    def schema(self) -> RecordSchema:
        # an arm's reach: 5 m of end-effector motion, a minute of history
        return RecordSchema(
            num_points=self.num_points, coords=("x", "y", "z"), optional=(), limits=(("coord", 5.0), ("t", 60.0))
        )


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _plan(start: np.ndarray, block: Block) -> list[tuple[str, float, np.ndarray, np.ndarray]]:
    """The grasp as (phase, duration, from, to) segments, each a minimum-jerk straight line."""
    top = np.array([block.x, block.y, block.height])
    hover, lifted = top + [0.0, 0.0, HOVER], top + [0.0, 0.0, LIFT]
    approach = max(1.5, float(np.linalg.norm(hover - start)) / SPEED)
    return [
        ("approach", approach, start, hover),
        ("descend", DESCEND_S, hover, top),
        ("grasp", GRASP_S, top, top),
        ("lift", LIFT_S, top, lifted),
    ]


def _position(plan, t: float) -> tuple[np.ndarray, str]:
    start = 0.0
    for phase, duration, a, b in plan:
        if t < start + duration:
            return a + (b - a) * _min_jerk((t - start) / duration), phase
        start += duration
    return plan[-1][3], "hold"


def _blocks(rng: np.random.Generator) -> list[Block]:
    colours = rng.choice(sorted(COLOURS), size=int(rng.integers(2, 4)), replace=False)
    placed: list[Block] = []
    while len(placed) < len(colours):  # rejection sampling; 3 blocks always fit
        x, y = rng.uniform(0.28, 0.62), rng.uniform(-0.25, 0.25)
        if all(math.hypot(x - b.x, y - b.y) >= 0.12 for b in placed):
            placed.append(Block(str(colours[len(placed)]), x, y, rng.uniform(0.04, 0.06), rng.uniform(0.03, 0.09)))
    return placed


def scene_samples(index: int, seed: int, cfg: ReachingConfig = ReachingConfig()) -> list[Sample]:
    """All samples of reaching scene ``index`` (depends only on ``seed`` and ``index``)."""
    rng = np.random.default_rng([seed, index])
    blocks = _blocks(rng)
    target = blocks[0]
    start = np.array([target.x, target.y, 0.0])
    while math.hypot(start[0] - target.x, start[1] - target.y) < 0.2:  # start away from the block
        start = np.array([rng.uniform(0.2, 0.65), rng.uniform(-0.3, 0.3), rng.uniform(0.18, 0.32)])
    plan = _plan(start, target)
    scene_id = f"table-{index:04d}"
    samples = []
    for k in range(cfg.samples_per_scene):
        j = HISTORY_STEPS + k
        now, phase = _position(plan, j * DT)
        history = []
        for i in range(j - HISTORY_STEPS, j + 1):
            rel = _position(plan, i * DT)[0] - now
            history.append({"t": round((i - j) * DT, 6), "x": float(rel[0]), "y": float(rel[1]), "z": float(rel[2])})
        history[-1].update(x=0.0, y=0.0, z=0.0)
        future = np.stack([_position(plan, (j + m) * DT)[0] - now for m in range(1, cfg.num_points + 1)])
        meta = {
            "source": "synthetic-reaching",
            "seed": seed,
            "scene_index": index,
            "frame": j,
            "target_colour": target.colour,
            "phase": phase,
            "blocks": len(blocks),
            "end_effector": [round(float(v), 4) for v in now],
            "target": [round(target.x, 4), round(target.y, 4), round(target.height, 4)],
        }
        samples.append(
            Sample(
                f"{scene_id}-{k:02d}", scene_id, render_table_view(blocks, now, cfg.image_size), history, future, meta
            )
        )
    return samples


def write_dataset(
    out_dir: str, num_scenes: int, seed: int, cfg: ReachingConfig, split_sizes: dict, split_seed: int
) -> dict:
    """Generate, write ``records.jsonl`` + ``images/`` + ``splits.json``; return a summary.
    ``split_sizes``: :func:`~recipe.fire_vla.data.splits.split_sizes` of the run's ``data`` section."""
    if num_scenes < 1:
        raise ValueError(f"reaching: num_scenes must be >= 1, got {num_scenes}")
    records = [s for i in range(num_scenes) for s in scene_samples(i, seed, cfg)]
    os.makedirs(out_dir, exist_ok=True)
    write_records(records, os.path.join(out_dir, "records.jsonl"), root=out_dir, schema=cfg.schema)
    manifest = make_splits(
        records, seed=split_seed, **split_sizes, source_report={"source": "synthetic-reaching", "seed": seed}
    )
    manifest.save(os.path.join(out_dir, "splits.json"))
    phases = [r.meta["phase"] for r in records]
    return {
        "out": out_dir,
        "scenes": num_scenes,
        "samples": len(records),
        "phases": {p: phases.count(p) for p in PHASE_WORDS},
        "splits": manifest.summary(),
    }


def write_synthetic(cfg: JobConfig, out_dir: str) -> dict:
    d = cfg.data
    return write_dataset(
        out_dir,
        d.num_scenes,
        seed=cfg.trainer.seed,
        split_sizes=split_sizes(d, cfg.rounds),
        split_seed=d.split_seed,
        cfg=ReachingConfig(d.samples_per_scene, d.image_size, cfg.task.num_points),
    )


# ---- prompts ------------------------------------------------------------------------------

_num = format_number  # no "-0.00"


def prompt_text(sample: Sample) -> str:
    """Instruction, current end-effector position, recent motion and the answer format. The point
    count is the record's (a task setting, not privileged: the values are never read)."""
    n, ee = len(sample.future), sample.meta["end_effector"]
    lines = [
        f"Pick up the {sample.meta['target_colour']} block.",
        f"End effector at x={_num(ee[0])}, y={_num(ee[1])}, z={_num(ee[2])} m (x forward, y left, z up).",
        "Its motion relative to now (m):",
    ]
    lines += [f"t={s['t']:.2f}s: x={_num(s['x'])}, y={_num(s['y'])}, z={_num(s['z'])}" for s in sample.history]
    lines.append(
        f"Reason briefly, then give the next {n} end-effector waypoints relative to now "
        f"(m, {DT} s apart) as <answer>(x1, y1, z1), ..., (x{n}, y{n}, z{n})</answer>."
    )
    return "\n".join(lines)


def student_context(sample: Sample, image: Any = None) -> list[dict]:
    """Student messages c^S: the camera image + :func:`prompt_text`."""
    return student_messages(prompt_text(sample), image=sample.image if image is None else image)


def teacher_context(sample: Sample, student: list[dict] | None = None) -> list[dict]:
    """Teacher messages c^T: the student messages + ``<priv>`` the true future ``</priv>`` (Eq. 5)."""
    return teacher_messages(student if student is not None else student_context(sample), sample.future)


def reasoning_text(sample: Sample) -> str:
    """One sentence from the sample: the named block's place and height, and the current phase."""
    x, y, height = sample.meta["target"]
    return (
        f"The {sample.meta['target_colour']} block is at x {_num(x)}, y {_num(y)}, "
        f"{round(height * 100)} cm tall; {PHASE_WORDS[sample.meta['phase']]}."
    )


def sft_target(sample: Sample) -> str:
    """Reasoning sentence, newline, ``<answer>`` with the true future (two decimals)."""
    return reasoning_text(sample) + "\n" + format_answer(sample.future, decimals=2)


def text_corpus(records: Iterable[Sample], include_privileged: bool = False) -> Iterator[str]:
    """Prompt + (optionally the ``<priv>`` line) + SFT target per sample, for the tiny tokenizer."""
    for sample in records:
        parts = [prompt_text(sample)] + ([privileged_text(sample.future)] if include_privileged else [])
        yield "\n".join(parts + [sft_target(sample)])


# ---- the task -----------------------------------------------------------------------------


def default_horizons(num_points: int) -> dict[str, int]:
    """L2@0.5s, L2@1s and L2@<last>: the 2nd, 4th and last waypoint (8 points: 0.5 s, 1 s, 2 s)."""
    return {f"{(k + 1) * DT:g}s": k for k in sorted({1, 3, num_points - 1}) if k < num_points}


def reaching_task(settings: TaskConfig) -> Task:
    if settings.dim != 3 or settings.num_points < 2:
        raise ValueError(
            f"task: reaching answers >= 2 (x, y, z) waypoints; got task.num_points="
            f"{settings.num_points}, task.dim={settings.dim}"
        )
    return Task(
        settings=replace(settings, horizons=dict(settings.horizons or default_horizons(settings.num_points))),
        schema=ReachingConfig(num_points=settings.num_points).schema,
        write_synthetic=write_synthetic,
        student_context=student_context,
        teacher_context=teacher_context,
        sft_target=sft_target,
        text_corpus=text_corpus,
        frame_text="Errors are Euclidean distances in metres between a predicted end-effector waypoint and the "
        "true one, relative to the current end-effector position (x forward, y left, z up); "
        f"waypoints are {DT} s apart.",
        reward_text=f"Reward is reaching_3d, 1 / (1 + mean squared waypoint distance / ({REACH_TOLERANCE:g} m)^2); "
        "an invalid answer earns 0.",
        agent="end effector",
    )


TASKS.register("reaching", reaching_task)
