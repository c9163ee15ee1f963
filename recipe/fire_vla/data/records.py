"""The sample record: one sample = image + history + hidden future (docs/design.md, "Data record").

Driving (the default :data:`DRIVING_SCHEMA`): ego frame, origin at the current ego pose, x forward,
y left, metres. ``future`` holds the ego's positions at +0.5, ..., +3.0 s (6 x [x, y]); ``history``
the past ego states, oldest first, ending with the current state at t = 0 (which is therefore at
x = y = 0). Another task describes its rows with its own :class:`RecordSchema` (future shape,
history keys) and shares the loader, the writer and :class:`DrivingSample` (alias :data:`Sample`).

On disk a dataset is a JSONL file (one record per line) plus image files; ``image`` in the JSONL is
the image path relative to the dataset directory (``root``). In memory ``image`` is an absolute
path or a ``PIL.Image`` (e.g. freshly rendered synthetic images before they are written).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

from ..files import atomic_write_text, open_rgb

NUM_WAYPOINTS = 6
WAYPOINT_DT = 0.5  # seconds between future waypoints
HISTORY_OPTIONAL = ("v", "a", "yaw_rate", "steer")
RECORD_FIELDS = ("sample_id", "scene_id", "image", "history", "future", "meta")


class RecordError(ValueError):
    """A dataset row is malformed; the message names the row and the field."""


@dataclass(frozen=True)
class RecordSchema:
    """What one task's rows hold: ``future`` is ``[num_points, len(coords)]``; every history state
    has ``t`` + ``coords`` (+ any of ``optional``) and the last one is the origin at t = 0."""

    num_points: int = NUM_WAYPOINTS
    coords: tuple[str, ...] = ("x", "y")
    optional: tuple[str, ...] = HISTORY_OPTIONAL
    #: the largest magnitude a value can plausibly have, per history key (``coord``: any coordinate of
    #: the history or the future): a larger one is a unit or conversion error, refused at load rather
    #: than trained on (driving: 1 km, a minute of history, 100 m/s, 50 m/s2, 10 rad/s, 10 rad)
    limits: tuple[tuple[str, float], ...] = (
        ("coord", 1000.0),
        ("t", 60.0),
        ("v", 100.0),
        ("a", 50.0),
        ("yaw_rate", 10.0),
        ("steer", 10.0),
    )

    def limit(self, key: str) -> float:
        """The plausible magnitude bound of history key ``key`` (a coordinate: ``coord``'s)."""
        return dict(self.limits)["coord" if key in self.coords else key]

    @property
    def dim(self) -> int:
        return len(self.coords)

    @property
    def required(self) -> tuple[str, ...]:
        return ("t", *self.coords)

    @property
    def point_name(self) -> str:
        """``[x, y] pairs`` / ``[x, y, z] points``, for messages."""
        return f"[{', '.join(self.coords)}] " + ("pairs" if self.dim == 2 else "points")


#: The driving rows (6 x [x, y] futures, ego states with optional v, a, yaw_rate, steer).
DRIVING_SCHEMA = RecordSchema()


@dataclass
class DrivingSample:
    sample_id: str
    scene_id: str
    image: Any  # absolute path (str) or PIL.Image
    history: list[dict]  # [{t, x, y, optional v, a, yaw_rate, steer}], oldest first, last at t=0
    future: np.ndarray  # [num_points, dim] float64 (driving: [6, 2], ego frame)
    meta: dict = field(default_factory=dict)

    def load_image(self) -> Image.Image:
        """The front image as RGB (opened from disk when ``image`` is a path)."""
        if isinstance(self.image, Image.Image):
            return self.image.convert("RGB")
        return open_rgb(self.image)

    @property
    def current(self) -> dict:
        """The current ego state (the history entry at t = 0)."""
        return self.history[-1]


#: The record type every task shares (the name says where it started).
Sample = DrivingSample


# Qwen2.5(-VL)'s special tokens all read <|name|> (<|im_start|>, <|im_end|>, <|vision_start|>,
# <|image_pad|>, <|endoftext|>, ...): in a record's text one would open or close a chat turn or
# fake an image once the template renders it (a second system turn, say), so none may appear.
SPECIAL_TOKEN = re.compile(r"<\|[^|<>\s]{1,64}\|>")


def _special_tokens(value: Any, where: str, name: str) -> None:
    """RecordError for the first string in ``value`` (a record field, nested) holding a special token."""
    if isinstance(value, str):
        hit = SPECIAL_TOKEN.search(value)
        if hit:
            raise RecordError(
                f"{where}: field {name!r} holds {hit.group()!r}, a special token of the model's chat "
                "template: text from data must not open, close or fake chat turns or images"
            )
    elif isinstance(value, dict):
        for key, item in value.items():
            _special_tokens(item, where, f"{name}.{key}" if name else str(key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _special_tokens(item, where, f"{name}[{i}]")


def _where(source: str, row: int) -> str:
    return f"{source}: row {row}"


def _finite(value: Any, where: str, name: str, limit: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RecordError(f"{where}: field {name!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise RecordError(f"{where}: field {name!r} is not finite ({value!r})")
    if abs(value) > limit:
        raise RecordError(f"{where}: field {name!r} is {value!r}, beyond the plausible +-{limit:g} of this task")
    return float(value)


def validate_history(history: Any, where: str, schema: RecordSchema = DRIVING_SCHEMA) -> list[dict]:
    """Check the history list; return a clean copy (floats, known keys only)."""
    if not isinstance(history, list) or not history:
        raise RecordError(f"{where}: field 'history' must be a non-empty list of ego states")
    clean = []
    for k, state in enumerate(history):
        name = f"history[{k}]"
        if not isinstance(state, dict):
            raise RecordError(f"{where}: field {name!r} must be an object, got {type(state).__name__}")
        unknown = set(state) - set(schema.required) - set(schema.optional)
        if unknown:
            raise RecordError(f"{where}: field {name!r} has unknown keys {sorted(unknown)}")
        entry = {}
        for key in schema.required:
            if key not in state:
                raise RecordError(f"{where}: field '{name}.{key}' is missing")
            entry[key] = _finite(state[key], where, f"{name}.{key}", schema.limit(key))
        for key in schema.optional:
            if state.get(key) is not None:
                entry[key] = _finite(state[key], where, f"{name}.{key}", schema.limit(key))
        clean.append(entry)
    times = [s["t"] for s in clean]
    if any(b <= a for a, b in zip(times, times[1:])):
        raise RecordError(f"{where}: field 'history' times must increase strictly, got {times}")
    last = clean[-1]
    if any(abs(last[key]) > 1e-6 for key in schema.required):
        origin = ", ".join(f"{key}=0" for key in schema.required)
        raise RecordError(f"{where}: field 'history' must end with the current state {origin}, got {last}")
    return clean


def validate_future(future: Any, where: str, schema: RecordSchema = DRIVING_SCHEMA) -> np.ndarray:
    """Check the future waypoints: exactly ``schema.num_points`` finite points (driving: 6 [x, y] pairs)."""
    try:
        arr = np.asarray(future, dtype=np.float64)
    except (TypeError, ValueError):
        raise RecordError(f"{where}: field 'future' must be {schema.num_points} {schema.point_name}") from None
    if arr.ndim != 2 or arr.shape[1] != schema.dim:
        raise RecordError(f"{where}: field 'future' must be a list of {schema.point_name}, got shape {arr.shape}")
    if arr.shape[0] != schema.num_points:
        raise RecordError(f"{where}: field 'future' must have {schema.num_points} waypoints, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise RecordError(f"{where}: field 'future' contains non-finite values")
    bound = schema.limit(schema.coords[0])
    if np.any(np.abs(arr) > bound):
        point, axis = (int(i) for i in np.argwhere(np.abs(arr) > bound)[0])
        raise RecordError(
            f"{where}: field 'future[{point}].{schema.coords[axis]}' is {float(arr[point, axis])!r}, beyond the "
            f"plausible +-{bound:g} of this task"
        )
    return arr


def record_from_dict(row_data: Any, root: str, where: str, schema: RecordSchema = DRIVING_SCHEMA) -> DrivingSample:
    """Validate one JSON row and build the sample (``image`` becomes an absolute path)."""
    if not isinstance(row_data, dict):
        raise RecordError(f"{where}: a record must be a JSON object")
    for key in RECORD_FIELDS:
        if key not in row_data and key != "meta":
            raise RecordError(f"{where}: field {key!r} is missing")
    for key in ("sample_id", "scene_id", "image"):
        if not isinstance(row_data[key], str) or not row_data[key]:
            raise RecordError(f"{where}: field {key!r} must be a non-empty string")
    image = row_data["image"]
    image_path = os.path.normpath(os.path.join(root, image))
    if os.path.isabs(image) or os.path.relpath(image_path, os.path.normpath(root)).split(os.sep)[0] == "..":
        raise RecordError(
            f"{where}: field 'image' is {image!r}, outside the dataset's image directory {root}: image "
            "paths are relative to it and stay inside it"
        )
    if not os.path.isfile(image_path):
        raise RecordError(f"{where}: field 'image': file not found: {image_path}")
    meta = row_data.get("meta") or {}
    if not isinstance(meta, dict):
        raise RecordError(f"{where}: field 'meta' must be an object")
    return DrivingSample(
        sample_id=row_data["sample_id"],
        scene_id=row_data["scene_id"],
        image=os.path.abspath(image_path),
        history=validate_history(row_data["history"], where, schema),
        future=validate_future(row_data["future"], where, schema),
        meta=meta,
    )


def load_records(
    path_jsonl: str, root: str | None = None, schema: RecordSchema = DRIVING_SCHEMA
) -> list[DrivingSample]:
    """Read and validate a JSONL dataset; ``root`` (default: the JSONL's directory) is the directory
    image paths are relative to. Raises :class:`RecordError` naming the row (1-based line) and field."""
    root = os.path.dirname(os.path.abspath(path_jsonl)) if root is None else root
    records: list[DrivingSample] = []
    seen: dict[str, int] = {}
    with open(path_jsonl, encoding="utf-8") as handle:
        for row, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            where = _where(path_jsonl, row)
            try:
                data = json.loads(line)
            except json.JSONDecodeError as err:
                raise RecordError(f"{where}: invalid JSON ({err.msg})") from None
            _special_tokens(data, where, "")
            sample = record_from_dict(data, root, where, schema)
            if sample.sample_id in seen:
                raise RecordError(
                    f"{where}: field 'sample_id' {sample.sample_id!r} duplicates row {seen[sample.sample_id]}"
                )
            seen[sample.sample_id] = row
            records.append(sample)
    return records


def _rounded(value: float) -> float:
    # 6 decimals (micrometres) keep the JSONL small and byte-stable; "+ 0.0" drops the sign of -0.0.
    return round(float(value), 6) + 0.0


def record_to_dict(sample: DrivingSample, root: str, image_dir: str = "images") -> dict:
    """The JSON row of a sample; a PIL image is saved as ``root/image_dir/<sample_id>.png``."""
    if isinstance(sample.image, Image.Image):
        rel = f"{image_dir}/{sample.sample_id}.png"
        os.makedirs(os.path.join(root, image_dir), exist_ok=True)
        sample.image.save(os.path.join(root, rel), format="PNG")
    else:
        rel = os.path.relpath(os.path.abspath(sample.image), os.path.abspath(root))
        rel = rel.replace(os.sep, "/")
    return {
        "sample_id": sample.sample_id,
        "scene_id": sample.scene_id,
        "image": rel,
        "history": [{k: _rounded(v) for k, v in state.items()} for state in sample.history],
        "future": [[_rounded(v) for v in point] for point in np.asarray(sample.future)],
        "meta": sample.meta,
    }


def write_records(
    records: Iterable[DrivingSample], path_jsonl: str, root: str | None = None, schema: RecordSchema = DRIVING_SCHEMA
) -> int:
    """Write samples as JSONL (image paths relative to ``root``, default the JSONL's directory);
    returns the number written. Every row is validated so a bad sample never reaches disk silently,
    and the file appears whole or not at all."""
    root = os.path.dirname(os.path.abspath(path_jsonl)) if root is None else root
    lines = []
    for count, sample in enumerate(records, start=1):
        row = record_to_dict(sample, root)
        record_from_dict(json.loads(json.dumps(row)), root, f"{path_jsonl}: record {count}", schema)
        lines.append(json.dumps(row, sort_keys=True) + "\n")
    # Atomic (temp file + fsync + rename): a refused sample or a crash leaves the old file or none.
    atomic_write_text(path_jsonl, "".join(lines))
    return len(lines)
