"""Synthetic driving scenes: the embedded default dataset (deterministic by seed, CPU-fast).

Each scene is one continuous drive along a road whose curvature changes smoothly between random
segments, at a speed that drifts smoothly around a cruise value; in most scenes the ego meets a stop
line or an obstacle, brakes to a stop, waits, and drives on. Every 0.5 s key frame becomes a sample:
the past states, the true positions at +0.5..+3.0 s in the current ego frame, and a rendered front
view (:mod:`render`). The upcoming curvature and the stop line / obstacle are visible in the image
before they show up in the motion, so the history alone cannot tell what comes next.

Scene ``i`` depends only on ``(seed, i)``: adding scenes never changes the earlier ones.

CLI, on the job's grammar: ``python -m recipe.fire_vla.data.synthetic data.root=DIR data.num_scenes=48``
writes ``DIR/records.jsonl``, ``DIR/images/*.png`` and ``DIR/splits.json`` (the dataset a job with
the same keys generates) and prints a summary.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from .records import NUM_WAYPOINTS, WAYPOINT_DT, DrivingSample, write_records
from .render import ROAD_STEP, Camera, RoadView, render_front_view

SIM_DT = 0.05  # s; integration step
STEPS_PER_FRAME = int(round(WAYPOINT_DT / SIM_DT))
VIEW_RANGE = 45.0  # m of road rendered ahead (farther is within ~5 rows of the horizon)
CURVATURE_RAMP = 12.0  # m over which the curvature moves to the next segment's value
SPEED_GAIN = 1.0  # 1/s; how fast the ego tracks its (drifting) target speed
MAX_CRUISE_ACCEL = 1.5  # m/s^2
STOP_MARGIN = {"stop_line": 1.5, "obstacle": 6.0}  # m between the stop point and the event


@dataclass(frozen=True)
class SyntheticConfig:
    samples_per_scene: int = 8
    history_steps: int = 3  # past key frames per sample (t = -1.5, -1.0, -0.5) + the current one
    image_size: int = 112  # square; a multiple of 28 (patch 14, merge 2)
    event_probability: float = 0.6
    max_curvature: float = 0.03  # 1/m (radius >= 33 m)
    speed_range: tuple[float, float] = (5.0, 12.0)  # m/s cruise speed

    @property
    def num_frames(self) -> int:
        return self.history_steps + self.samples_per_scene + NUM_WAYPOINTS


class _Road:
    """Lane centreline on a 0.5 m arc-length grid in a world frame."""

    def __init__(self, rng: np.random.Generator, length: float, max_curvature: float):
        self.s = np.arange(0.0, length + ROAD_STEP, ROAD_STEP)
        self.kappa = self._curvature(rng, max_curvature)
        heading0 = rng.uniform(-np.pi, np.pi)  # arbitrary world heading: the ego frame removes it
        self.heading = heading0 + np.concatenate([[0.0], np.cumsum(self.kappa[:-1] * ROAD_STEP)])
        self.x = np.concatenate([[0.0], np.cumsum(np.cos(self.heading[:-1]) * ROAD_STEP)])
        self.y = np.concatenate([[0.0], np.cumsum(np.sin(self.heading[:-1]) * ROAD_STEP)])

    def _curvature(self, rng: np.random.Generator, max_curvature: float) -> np.ndarray:
        kappa = np.empty_like(self.s)
        start, previous = 0.0, rng.uniform(-max_curvature, max_curvature) * (rng.random() < 0.6)
        kappa[:] = previous
        while start < self.s[-1]:
            start += rng.uniform(15.0, 45.0)
            target = 0.0 if rng.random() < 0.35 else rng.uniform(-max_curvature, max_curvature)
            # Cosine ramp: curvature (and so yaw rate) changes smoothly, never in a step.
            ramp = np.clip((self.s - start) / CURVATURE_RAMP, 0.0, 1.0)
            blend = 0.5 - 0.5 * np.cos(np.pi * ramp)
            after = self.s >= start
            kappa[after] = (previous + (target - previous) * blend)[after]
            previous = target
        return kappa

    def pose(self, s):
        return (np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.heading))

    def curvature(self, s):
        return np.interp(s, self.s, self.kappa)


def _to_ego(px, py, x0, y0, heading0):
    """World points -> ego frame at (x0, y0, heading0): R0^T (p - p0)."""
    c, s = np.cos(heading0), np.sin(heading0)
    dx, dy = np.asarray(px) - x0, np.asarray(py) - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def _drive(rng: np.random.Generator, cfg: SyntheticConfig) -> dict:
    """Integrate the longitudinal motion; return per-key-frame arrays and the event."""
    cruise = rng.uniform(*cfg.speed_range)
    amplitude, period, phase = rng.uniform(0.0, 1.5), rng.uniform(6.0, 14.0), rng.uniform(0, 2 * np.pi)
    decel = rng.uniform(2.0, 3.5)
    event = None
    if rng.random() < cfg.event_probability:
        kind = "stop_line" if rng.random() < 0.5 else "obstacle"
        first_sample_t = cfg.history_steps * WAYPOINT_DT
        last_sample_t = first_sample_t + (cfg.samples_per_scene - 1) * WAYPOINT_DT
        arrive = rng.uniform(first_sample_t + 1.0, last_sample_t + 3.0)
        # Far enough that braking starts after t = 0 at a normal deceleration.
        position = max(cruise * arrive, cruise**2 / (2 * decel) + STOP_MARGIN[kind] + 10.0)
        event = {"kind": kind, "s": position, "wait": rng.uniform(1.0, 2.5)}

    s, v, a = 0.0, cruise + amplitude * np.sin(phase), 0.0
    braking, stopped_for, cleared = False, 0.0, event is None
    frames = {"t": [], "s": [], "v": [], "a": [], "pending": [], "braking": []}
    for step in range((cfg.num_frames - 1) * STEPS_PER_FRAME + 1):
        t = step * SIM_DT
        if step % STEPS_PER_FRAME == 0:
            for key, value in zip(frames, (t, s, v, a, not cleared, braking)):
                frames[key].append(value)
        if not cleared:
            to_stop = event["s"] - STOP_MARGIN[event["kind"]] - s
            braking = braking or to_stop <= v * v / (2 * decel) + v * SIM_DT
        if braking and (v <= 0.05 or to_stop <= 0.02):
            v, a = 0.0, 0.0
            stopped_for += SIM_DT
            if stopped_for >= event["wait"]:  # the line is served / the obstacle has moved off
                braking, cleared = False, True
            continue
        if braking:
            a = -min(v * v / (2 * max(to_stop, 0.05)), 8.0)
        else:
            target = cruise + amplitude * np.sin(2 * np.pi * t / period + phase)
            a = float(np.clip(SPEED_GAIN * (target - v), -MAX_CRUISE_ACCEL, MAX_CRUISE_ACCEL))
        s += max(v * SIM_DT + 0.5 * a * SIM_DT**2, 0.0)
        v = max(v + a * SIM_DT, 0.0)
    out = {key: np.asarray(value) for key, value in frames.items()}
    out["event"] = event
    return out


def _road_view(road: _Road, s0: float, pose0, event: dict | None, pending: bool) -> tuple[RoadView, dict]:
    ahead = s0 + ROAD_STEP * np.arange(1, int(VIEW_RANGE / ROAD_STEP) + 1)
    px, py, heading = road.pose(ahead)
    centre = _to_ego(px, py, *pose0)
    normal = np.stack([-np.sin(heading - pose0[2]), np.cos(heading - pose0[2])], axis=-1)
    view, seen = RoadView(centre=centre, normal=normal), {"event": None, "event_distance": None}
    if event is not None and pending and 0.0 < event["s"] - s0 <= VIEW_RANGE - ROAD_STEP:
        index = min(max(int(round((event["s"] - s0) / ROAD_STEP)) - 1, 0), len(ahead) - 2)
        if event["kind"] == "stop_line":
            view.stop_line = index
        else:
            view.obstacle = index
        seen = {"event": event["kind"], "event_distance": round(float(event["s"] - s0), 3)}
    return view, seen


def scene_samples(index: int, seed: int, cfg: SyntheticConfig = SyntheticConfig()) -> list[DrivingSample]:
    """All samples of synthetic scene ``index`` (depends only on ``seed`` and ``index``)."""
    rng = np.random.default_rng([seed, index])
    drive = _drive(rng, cfg)
    road = _Road(rng, float(drive["s"][-1]) + VIEW_RANGE + 10.0, cfg.max_curvature)
    px, py, heading = road.pose(drive["s"])
    yaw_rate = drive["v"] * road.curvature(drive["s"])
    cam = Camera.square(cfg.image_size)
    scene_id = f"scene-{index:04d}"
    samples = []
    for k in range(cfg.samples_per_scene):
        j = cfg.history_steps + k  # current key frame
        pose0 = (px[j], py[j], heading[j])
        past = range(j - cfg.history_steps, j + 1)
        hist_xy = _to_ego(px[past.start : j + 1], py[past.start : j + 1], *pose0)
        history = [
            {
                "t": round((i - j) * WAYPOINT_DT, 6),
                "x": float(hist_xy[n, 0]),
                "y": float(hist_xy[n, 1]),
                "v": float(drive["v"][i]),
                "a": float(drive["a"][i]),
                "yaw_rate": float(yaw_rate[i]),
            }
            for n, i in enumerate(past)
        ]
        history[-1].update(x=0.0, y=0.0)
        future = _to_ego(px[j + 1 : j + 1 + NUM_WAYPOINTS], py[j + 1 : j + 1 + NUM_WAYPOINTS], *pose0)
        view, seen = _road_view(road, drive["s"][j], pose0, drive["event"], bool(drive["pending"][j]))
        meta = {
            "source": "synthetic",
            "seed": seed,
            "scene_index": index,
            "frame": j,
            "speed": round(float(drive["v"][j]), 3),
            "curvature": round(float(road.curvature(drive["s"][j])), 5),
            "curvature_ahead": round(float(road.curvature(drive["s"][j] + 20.0)), 5),
            "brakes_in_future": bool(drive["braking"][j + 1 : j + 1 + NUM_WAYPOINTS].any()),
            **seen,
        }
        samples.append(
            DrivingSample(
                sample_id=f"{scene_id}-{k:02d}",
                scene_id=scene_id,
                image=render_front_view(view, cam),
                history=history,
                future=future,
                meta=meta,
            )
        )
    return samples


def generate_scenes(num_scenes: int, seed: int = 0, cfg: SyntheticConfig = SyntheticConfig()) -> list[DrivingSample]:
    """Samples of scenes ``0..num_scenes-1``, images in memory (PIL)."""
    if num_scenes < 1:
        raise ValueError(f"generate_scenes: num_scenes must be >= 1, got {num_scenes}")
    return [sample for i in range(num_scenes) for sample in scene_samples(i, seed, cfg)]


def write_dataset(
    out_dir: str, num_scenes: int, seed: int, cfg: SyntheticConfig, split_sizes: dict, split_seed: int
) -> dict:
    """Generate, write ``records.jsonl`` + ``images/`` + ``splits.json``; return a summary.
    ``split_sizes``: :func:`~recipe.fire_vla.data.splits.split_sizes` of the run's ``data`` section."""
    from .splits import make_splits  # local: splits is independent of the generator

    records = generate_scenes(num_scenes, seed, cfg)
    os.makedirs(out_dir, exist_ok=True)
    write_records(records, os.path.join(out_dir, "records.jsonl"), root=out_dir)
    manifest = make_splits(
        records,
        seed=split_seed,
        **split_sizes,
        source_report={"source": "synthetic", "seed": seed, "dropped_short_future": 0},
    )
    manifest.save(os.path.join(out_dir, "splits.json"))
    events = [r.meta["event"] for r in records]
    return {
        "out": out_dir,
        "scenes": num_scenes,
        "samples": len(records),
        "samples_seeing_stop_line": events.count("stop_line"),
        "samples_seeing_obstacle": events.count("obstacle"),
        "samples_braking_in_future": sum(r.meta["brakes_in_future"] for r in records),
        "splits": manifest.summary(),
    }


def main(argv: list[str] | None = None) -> dict:
    """``python -m recipe.fire_vla.data.synthetic data.root=OUT [key=value ...]``: the dataset that a job
    with the same keys generates under its run dir (``task``'s scenes sized by ``data.*``, generated
    from ``trainer.seed``, split by ``data.split_seed`` into ``rounds``), on the job's own grammar."""
    from ..config import as_config, compose_config
    from ..tasks import make_task
    from ..validation import validate_config

    overrides = sys.argv[1:] if argv is None else list(argv)
    composed = compose_config(overrides)
    validate_config(composed)
    cfg = as_config(composed)
    if not cfg.data.root:
        raise ValueError(
            "data.root: expected the directory to write the dataset to (records.jsonl, images/, splits.json)"
        )
    started = time.perf_counter()
    summary = make_task(cfg.task).write_synthetic(cfg, cfg.data.root)
    summary["seconds"] = round(time.perf_counter() - started, 2)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:  # a bad key or value: one line, as the job's entry says it
        raise SystemExit(f"error: {err}") from None
