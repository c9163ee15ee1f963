"""Tiny reference planners that show what the synthetic images add over the ego history.

* :func:`constant_velocity_yaw_rate`: extrapolates the current speed and yaw rate (no learning).
* :func:`fit_planner` / :func:`predict`: ridge least squares from features to the 12 future
  coordinates, on history features only or on history + image features. The image features are
  read back from rendered pixels only (lane-marking columns at fixed rows, the stop line's and
  the obstacle's rows), never from ``meta``, so a gap between the two fits is information the
  image carries and the history does not.

Meant for synthetic samples: the design matrix assumes every sample has the same history length.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .records import NUM_WAYPOINTS, WAYPOINT_DT, DrivingSample
from .render import CAMERA_HEIGHT, LANE_HALF_WIDTH, Camera

FEATURE_DISTANCES = (6.0, 8.0, 10.0, 13.0, 16.0, 20.0, 25.0, 30.0, 36.0)  # m ahead where the lane centre is read
STOP_LINE_RANGE = 30.0  # m; stop lines are looked for up to this distance
_HORIZONS = WAYPOINT_DT * np.arange(1, NUM_WAYPOINTS + 1)


def constant_velocity_yaw_rate(sample: DrivingSample) -> np.ndarray:
    """Future ``[6, 2]`` with the current speed and yaw rate held (arcs; a line at zero yaw rate)."""
    v = sample.current.get("v", 0.0)
    omega = sample.current.get("yaw_rate", 0.0)
    if abs(omega) < 1e-6:
        return np.stack([v * _HORIZONS, np.zeros_like(_HORIZONS)], axis=1)
    radius = v / omega
    return np.stack([radius * np.sin(omega * _HORIZONS), radius * (1 - np.cos(omega * _HORIZONS))], axis=1)


def history_features(sample: DrivingSample) -> np.ndarray:
    """Speed, acceleration, yaw rate, past positions, and two extrapolations of them
    (constant speed + yaw rate; constant acceleration along x)."""
    cur = sample.current
    past = [c for s in sample.history[:-1] for c in (s["x"], s["y"])]
    v, a, omega = cur.get("v", 0.0), cur.get("a", 0.0), cur.get("yaw_rate", 0.0)
    accel_x = np.maximum(v * _HORIZONS + 0.5 * a * _HORIZONS**2, 0.0)
    return np.concatenate([[v, a, omega, v * omega], past, constant_velocity_yaw_rate(sample).reshape(-1), accel_x])


def _runs(mask_row: np.ndarray, gap: int = 3) -> list[tuple[int, int]]:
    """Contiguous groups of True columns (gaps up to ``gap`` px merged): [(first, last), ...]."""
    cols = np.flatnonzero(mask_row)
    if cols.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(cols) > gap)
    starts = np.concatenate([[cols[0]], cols[breaks + 1]])
    ends = np.concatenate([cols[breaks], [cols[-1]]])
    return list(zip(starts.tolist(), ends.tolist()))


def image_features(image, cam: Camera | None = None) -> np.ndarray:
    """Lane-centre lateral offsets at :data:`FEATURE_DISTANCES` plus stop-line and obstacle cues,
    all measured on the pixels: white = marking, red = obstacle."""
    cam = cam or Camera.square(image.width)
    rgb = np.asarray(image.convert("RGB"), dtype=np.int16)
    white = (rgb > 200).all(axis=2)
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
    offsets, last = [], 0.0
    for dist in FEATURE_DISTANCES:
        row = int(round(cam.horizon + cam.focal * CAMERA_HEIGHT / dist))
        runs = _runs(white[row])
        lateral = [-(0.5 * (a + b) - cam.cx) * dist / cam.focal for a, b in runs]
        if len(runs) >= 2:
            last = 0.5 * (lateral[0] + lateral[-1])
        elif len(runs) == 1:  # one boundary visible: the side of the image tells which
            last = lateral[0] - LANE_HALF_WIDTH if lateral[0] > 0 else lateral[0] + LANE_HALF_WIDTH
        offsets.append(last)  # no marking at all: keep the nearer row's value
    stop_dist = obstacle_dist = 0.0
    # Nearest row first; beyond STOP_LINE_RANGE a curving boundary also looks like a long run.
    nearest, farthest = cam.height - 1, int(np.ceil(cam.horizon + cam.focal * CAMERA_HEIGHT / STOP_LINE_RANGE))
    for row in range(nearest, farthest - 1, -1):
        lane_px = cam.focal * 2 * LANE_HALF_WIDTH / cam.ground_distance(row)
        if any(b - a > 0.8 * lane_px for a, b in _runs(white[row], gap=1)):
            stop_dist = cam.ground_distance(row)
            break
    red_rows = np.flatnonzero(red.any(axis=1))
    if red_rows.size:
        obstacle_dist = cam.ground_distance(red_rows.max() + 1)
    cues = [float(stop_dist > 0), stop_dist, float(obstacle_dist > 0), obstacle_dist]
    return np.array(offsets + cues, dtype=np.float64)


def _image_terms(sample: DrivingSample, cam: Camera | None) -> np.ndarray:
    """Image cues placed where the ego would be at each horizon at its current speed: the lane
    centre's lateral offset there, and how far a seen stop line / obstacle cuts that distance."""
    feats = image_features(sample.load_image(), cam)
    offsets, (has_stop, stop_dist, has_obstacle, obstacle_dist) = feats[:-4], feats[-4:]
    reach = sample.current.get("v", 0.0) * _HORIZONS
    lateral = np.interp(reach, (0.0, *FEATURE_DISTANCES), (0.0, *offsets))
    stop_cut = has_stop * (np.minimum(reach, stop_dist) - reach)
    obstacle_cut = has_obstacle * (np.minimum(reach, obstacle_dist) - reach)
    return np.concatenate([feats, lateral, stop_cut, obstacle_cut])


def _design(samples: Sequence[DrivingSample], use_image: bool, cam: Camera | None) -> np.ndarray:
    rows = []
    for sample in samples:
        parts = [[1.0], history_features(sample)]
        if use_image:
            parts.append(_image_terms(sample, cam))
        rows.append(np.concatenate(parts))
    return np.asarray(rows)


def fit_planner(
    samples: Sequence[DrivingSample], use_image: bool, ridge: float = 1e-3, cam: Camera | None = None
) -> np.ndarray:
    """Ridge least-squares weights ``[F, 12]`` mapping features to the flattened future."""
    design = _design(samples, use_image, cam)
    target = np.stack([np.asarray(s.future).reshape(-1) for s in samples])
    gram = design.T @ design + ridge * np.eye(design.shape[1])
    return np.linalg.solve(gram, design.T @ target)


def predict(
    weights: np.ndarray, samples: Sequence[DrivingSample], use_image: bool, cam: Camera | None = None
) -> np.ndarray:
    """Predicted futures ``[N, 6, 2]``."""
    return (_design(samples, use_image, cam) @ weights).reshape(len(samples), NUM_WAYPOINTS, 2)


def mean_l2(pred: np.ndarray, samples: Sequence[DrivingSample]) -> float:
    """Mean over samples and waypoints of the Euclidean error (Avg L2)."""
    gt = np.stack([np.asarray(s.future) for s in samples])
    return float(np.linalg.norm(np.asarray(pred) - gt, axis=-1).mean())
