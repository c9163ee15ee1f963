"""nuScenes loader from the raw JSON tables (no devkit needed).

Expected layout (the standard download)::

    DATAROOT/
      samples/CAM_FRONT/*.jpg
      v1.0-trainval/   (or v1.0-mini, ...)
        scene.json sample.json sample_data.json ego_pose.json
        calibrated_sensor.json sensor.json log.json

Raw ``sample.json`` has no ``data`` field, so the CAM_FRONT key frame of each sample is found by
joining ``sample_data`` (``is_key_frame``) with ``calibrated_sensor`` -> ``sensor.channel``. Each
scene is walked along ``sample.next``. For key frame ``i`` with ego pose ``(R0, p0)`` (quaternion
``w, x, y, z``) every other pose maps into the current ego frame as ``R0^T (p - p0)``, keeping x
(forward) and y (left). Speed, acceleration and yaw rate come from backward differences of the
key-frame poses only (no CAN bus, and never from the future). Samples with fewer than 6 future key
frames are dropped and counted; scenes' first samples keep a shorter history.

A broken table raises one ValueError naming the table file, the row's token and the field (a
missing field, a wrong value, or a dangling token that names no row); a truncated table names its
file. The CLI writes ``records.jsonl`` and ``splits.json`` atomically, after both are built.

CLI, on the job's grammar (the keys the job then trains with):
``python -m recipe.fire_vla.data.nuscenes data.image_root=DATAROOT data.root=OUT [data.nuscenes.version=v1.0-mini]``;
the split sizes are the config's (``data.rl_prompts``, ``data.calib_*``, ``rounds``, ``data.split_seed``).
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
from omegaconf import OmegaConf

from .records import NUM_WAYPOINTS, DrivingSample, write_records

TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")


def load_tables(dataroot: str, version: str) -> dict[str, list[dict]]:
    """The raw tables of ``dataroot/version`` as lists of rows; a missing, truncated or
    malformed table raises one ValueError naming its file."""
    tables = {}
    for name in TABLES:
        path = os.path.join(dataroot, version, f"{name}.json")
        if not os.path.isfile(path):
            raise ValueError(f"nuScenes table not found: {path}")
        try:
            with open(path, encoding="utf-8") as handle:
                rows = json.load(handle)
        except ValueError as exc:  # JSONDecodeError (e.g. a truncated download) or bad UTF-8
            raise ValueError(f"nuScenes {path}: invalid JSON ({exc})") from None
        if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
            raise ValueError(f"nuScenes {path}: expected a JSON list of rows (objects)")
        tables[name] = rows
    return tables


class _Tables:
    """The raw tables by name and by token. Every read names the table file, the row's token and
    the field when it fails: a missing field, a wrong value, or a token that names no row."""

    def __init__(self, dataroot: str, version: str):
        self.dir = os.path.join(dataroot, version)
        self.rows = load_tables(dataroot, version)
        self.by_token: dict[str, dict[str, dict]] = {}
        for name, rows in self.rows.items():
            index = self.by_token[name] = {}
            for n, row in enumerate(rows, start=1):
                if not isinstance(row.get("token"), str):
                    raise ValueError(f"nuScenes {self._file(name)}: row {n}: field 'token' is missing or not a string")
                index[row["token"]] = row

    def _file(self, name: str) -> str:
        return os.path.join(self.dir, f"{name}.json")

    def _where(self, name: str, row: dict) -> str:
        return f"nuScenes {self._file(name)}: row {row['token']!r}"

    def get(self, name: str, row: dict, key: str, kind: type | None = None):
        if key not in row:
            raise ValueError(f"{self._where(name, row)}: field {key!r} is missing")
        if kind is not None and not isinstance(row[key], kind):
            raise ValueError(f"{self._where(name, row)}: field {key!r} must be a {kind.__name__}, got {row[key]!r}")
        return row[key]

    def follow(self, name: str, row: dict, key: str, target: str) -> dict:
        """The row of table ``target`` that ``row[key]`` names."""
        token = self.get(name, row, key)
        found = self.by_token[target].get(token) if isinstance(token, str) else None
        if found is None:
            raise ValueError(f"{self._where(name, row)}: field {key!r} = {token!r} names no row of {target}.json")
        return found

    def numbers(self, name: str, row: dict, key: str, count: int | None = None):
        """``count`` finite numbers as an array, or one finite float (``count=None``)."""
        value = self.get(name, row, key)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        shape = () if count is None else (count,)
        if isinstance(value, bool) or arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
            what = "a finite number" if count is None else f"{count} finite numbers"
            raise ValueError(f"{self._where(name, row)}: field {key!r} must be {what}, got {value!r}")
        return float(arr) if count is None else arr


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix of the unit quaternion ``(w, x, y, z)`` (nuScenes order)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def to_ego_frame(rotation: np.ndarray, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``R0^T (p - p0)`` for world points ``[N, 3]``; returns ``[N, 2]`` (x forward, y left)."""
    return ((np.asarray(points, dtype=np.float64) - origin) @ rotation)[:, :2]


def _yaw(rotation: np.ndarray) -> float:
    return math.atan2(rotation[1, 0], rotation[0, 0])


def _camera_key_frames(t: _Tables, channel: str) -> dict[str, dict]:
    """sample token -> its key-frame ``sample_data`` row on ``channel``."""
    channel_of_calib = {
        row["token"]: t.get("sensor", t.follow("calibrated_sensor", row, "sensor_token", "sensor"), "channel")
        for row in t.rows["calibrated_sensor"]
    }
    frames: dict[str, dict] = {}
    for row in t.rows["sample_data"]:
        calib = t.follow("sample_data", row, "calibrated_sensor_token", "calibrated_sensor")
        if t.get("sample_data", row, "is_key_frame") and channel_of_calib[calib["token"]] == channel:
            sample = t.follow("sample_data", row, "sample_token", "sample")["token"]
            if sample in frames:
                raise ValueError(f"nuScenes: sample {sample} has two {channel} key frames")
            frames[sample] = row
    return frames


def _walk(t: _Tables, scene: dict) -> list[dict]:
    """The scene's samples along ``first_sample_token`` and each ``next`` ("" ends the chain)."""
    chain, seen, table, row, key = [], set(), "scene", scene, "first_sample_token"
    while t.get(table, row, key):
        row = t.follow(table, row, key, "sample")
        if row["token"] in seen:
            raise ValueError(f"nuScenes: the sample.next chain of scene {scene['name']} loops at {row['token']!r}")
        seen.add(row["token"])
        chain.append(row)
        table, key = "sample", "next"
    return chain


def _motion(poses: list[tuple], times: list[float], k: int) -> dict:
    """Speed, acceleration, yaw rate at key frame ``k`` from frames ``k-2..k`` (whatever exists)."""
    out = {}

    def speed(j: int) -> float:
        rot, pos = poses[j]
        step = to_ego_frame(rot, pos, poses[j - 1][1][None])[0] * -1.0  # p_j - p_{j-1} in frame j
        return math.copysign(float(np.hypot(*step)), step[0]) / (times[j] - times[j - 1])

    if k >= 1:
        out["v"] = speed(k)
        turn = _yaw(poses[k][0]) - _yaw(poses[k - 1][0])
        out["yaw_rate"] = math.remainder(turn, 2 * math.pi) / (times[k] - times[k - 1])
    if k >= 2:
        out["a"] = (out["v"] - speed(k - 1)) / (times[k] - times[k - 1])
    return out


def _key_frame_poses(t: _Tables, data: list[dict]) -> tuple[list[tuple], list[float]]:
    """``([(R, p)] ego poses, timestamps in s)`` of the key-frame ``sample_data`` rows ``data``."""
    pose_rows = [t.follow("sample_data", d, "ego_pose_token", "ego_pose") for d in data]
    rt = [
        (
            quaternion_to_rotation(t.numbers("ego_pose", p, "rotation", 4)),
            t.numbers("ego_pose", p, "translation", 3),
        )
        for p in pose_rows
    ]
    times = [t.numbers("sample_data", d, "timestamp") / 1e6 for d in data]
    return rt, times


def _history_and_future(
    rt: list[tuple], times: list[float], i: int, history_steps: int
) -> tuple[list[dict], np.ndarray]:
    """Key frame ``i``'s past states (up to ``history_steps`` back, with motion) and its
    ``NUM_WAYPOINTS`` future positions, both in its ego frame."""
    rot0, pos0 = rt[i]
    past = range(max(0, i - history_steps), i + 1)
    xy = to_ego_frame(rot0, pos0, np.stack([rt[k][1] for k in past]))
    history = [
        {"t": round(times[k] - times[i], 6), "x": float(x), "y": float(y), **_motion(rt, times, k)}
        for k, (x, y) in zip(past, xy)
    ]
    history[-1].update(x=0.0, y=0.0)
    future = to_ego_frame(rot0, pos0, np.stack([rt[k][1] for k in range(i + 1, i + 1 + NUM_WAYPOINTS)]))
    return history, future


def load_nuscenes(
    dataroot: str, version: str = "v1.0-trainval", channel: str = "CAM_FRONT", history_steps: int = 3
) -> tuple[list[DrivingSample], dict]:
    """Samples of every scene (sorted by scene name) and a report of what was kept and dropped."""
    t = _Tables(dataroot, version)
    frames = _camera_key_frames(t, channel)
    report = {
        "version": version,
        "channel": channel,
        "scenes": 0,
        "key_frames": 0,
        "samples": 0,
        "dropped_short_future": 0,
        "dropped_no_camera": 0,
        "dropped_missing_image": 0,
    }
    records: list[DrivingSample] = []
    for scene in sorted(t.rows["scene"], key=lambda row: t.get("scene", row, "name", str)):
        chain = _walk(t, scene)
        location = t.follow("scene", scene, "log_token", "log").get("location")
        report["scenes"] += 1
        report["key_frames"] += len(chain)
        with_camera = [s for s in chain if s["token"] in frames]
        report["dropped_no_camera"] += len(chain) - len(with_camera)
        data = [frames[s["token"]] for s in with_camera]
        rt, times = _key_frame_poses(t, data)
        for i, (sample, frame) in enumerate(zip(with_camera, data)):
            if i + NUM_WAYPOINTS >= len(data):
                report["dropped_short_future"] += 1
                continue
            image = os.path.join(dataroot, t.get("sample_data", frame, "filename", str))
            if not os.path.isfile(image):
                report["dropped_missing_image"] += 1
                continue
            history, future = _history_and_future(rt, times, i, history_steps)
            meta = {
                "source": "nuscenes",
                "version": version,
                "scene_token": scene["token"],
                "location": location,
                "timestamp": frame["timestamp"],
            }
            records.append(
                DrivingSample(
                    sample_id=sample["token"],
                    scene_id=scene["name"],
                    image=image,
                    history=history,
                    future=future,
                    meta=meta,
                )
            )
    report["samples"] = len(records)
    return records, report


def scene_lists(path: str | None = None) -> dict[str, list[str]]:
    """Scene-name lists by split: a JSON file ``{"train": [...], "val": [...], ...}``, or the
    devkit's official lists (``nuscenes.utils.splits``) when ``nuscenes-devkit`` is installed."""
    if path is not None:
        with open(path, encoding="utf-8") as handle:
            lists = json.load(handle)
        if not isinstance(lists, dict) or not all(isinstance(v, list) for v in lists.values()):
            raise ValueError(f"{path}: a scene list file maps split names to lists of scene names")
        return {str(k): [str(s) for s in v] for k, v in lists.items()}
    try:
        from nuscenes.utils.splits import create_splits_scenes  # optional dependency
    except ImportError:
        raise ValueError(
            "scene_lists: pass a scene list JSON file, or install nuscenes-devkit for the official lists"
        ) from None
    return {str(k): list(v) for k, v in create_splits_scenes().items()}


def main(argv: list[str] | None = None) -> dict:
    """Convert ``data.image_root`` (the nuScenes dataroot) into ``data.root``, split by the config's
    sizes (module doc): ``data=nuscenes`` composed with the command's ``key=value`` overrides."""
    from ..config import as_config, compose_config
    from ..validation import validate_config
    from .splits import make_splits, split_sizes

    composed = compose_config(["data=nuscenes", *(sys.argv[1:] if argv is None else argv)])
    for key in ("root", "image_root"):
        if OmegaConf.is_missing(composed.data, key) or not composed.data[key]:
            raise ValueError(
                f"data.{key}: required (data.image_root=DATAROOT: the nuScenes download; "
                "data.root=OUT: where records.jsonl and splits.json go)"
            )
    validate_config(composed)
    cfg = as_config(composed)
    d, source = cfg.data, cfg.data.nuscenes
    records, report = load_nuscenes(d.image_root, source.version)
    lists = scene_lists(source.scene_lists or None)
    for key, name in (("eval_list", source.eval_list), ("train_list", source.train_list)):
        if name not in lists:
            raise ValueError(f"data.nuscenes.{key}: scene list {name!r} not found; available: {sorted(lists)}")
    sizes = {k: v for k, v in split_sizes(d, cfg.rounds).items() if k != "eval_scenes"}  # eval: the list
    # Splits first, then both files atomically: a failed conversion leaves no partial output.
    manifest = make_splits(
        records,
        eval_scenes=lists[source.eval_list],
        train_scenes=lists[source.train_list],
        seed=d.split_seed,
        source_report=report,
        **sizes,
    )
    write_records(records, os.path.join(d.root, "records.jsonl"), root=d.image_root)
    manifest.save(os.path.join(d.root, "splits.json"))
    summary = {
        "records": os.path.join(d.root, "records.jsonl"),
        "image_root": os.path.abspath(d.image_root),
        **manifest.summary(),
    }
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:  # a bad key, value or table: one line, as the job's entry says it
        raise SystemExit(f"error: {err}") from None
