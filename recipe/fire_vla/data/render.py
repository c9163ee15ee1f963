"""Front-view rendering of a synthetic road with PIL (pinhole camera, flat ground).

The camera sits at the ego origin, ``CAMERA_HEIGHT`` above a flat ground, looking along +x with no
pitch, so a ground point (X forward, Y left) maps to column ``cx - f Y / X`` and row
``horizon + f h / X``. Rows above the horizon are sky. What is drawn — road surface, solid lane
boundaries, a stop line across the lane, an obstacle box — is exactly what the future depends on
beyond the history, so the image carries the upcoming curvature and the reason to brake.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

CAMERA_HEIGHT = 1.5  # m
LANE_HALF_WIDTH = 1.75  # m, ego lane centre to each boundary marking
ROAD_HALF_WIDTH = 2.6  # m, asphalt beyond the markings
MARKING_WIDTH = 0.15  # m
STOP_LINE_DEPTH = 0.5  # m along the road
OBSTACLE_WIDTH = 1.8  # m
OBSTACLE_HEIGHT = 1.5  # m
NEAR_CLIP = 0.5  # m; ground closer than this is behind the image bottom anyway
ROAD_STEP = STOP_LINE_DEPTH  # m between consecutive RoadView.centre points

SKY = (135, 180, 230)
GRASS = (70, 120, 60)
ASPHALT = (90, 90, 90)
MARKING = (245, 245, 245)
OBSTACLE = (180, 30, 30)


@dataclass(frozen=True)
class Camera:
    width: int = 112
    height: int = 112
    focal: float = 112.0  # px (53 deg horizontal field of view at width 112)
    horizon: float = 28.0  # row of the horizon (high, so most rows show the road)

    @classmethod
    def square(cls, size: int) -> Camera:
        """The synthetic dataset's camera for ``size`` x ``size`` images (scaled from 112)."""
        return cls(width=size, height=size, focal=float(size), horizon=float(round(size / 4)))

    @property
    def cx(self) -> float:
        return self.width / 2.0

    def project(self, ground: np.ndarray) -> np.ndarray:
        """Ground points ``[N, 2]`` (X forward, Y left, X > 0) -> pixel ``[N, 2]`` (col, row)."""
        ground = np.asarray(ground, dtype=np.float64)
        x, y = ground[:, 0], ground[:, 1]
        return np.stack([self.cx - self.focal * y / x, self.horizon + self.focal * CAMERA_HEIGHT / x], axis=1)

    def ground_distance(self, row: float) -> float:
        """Forward distance X of the ground seen at pixel row ``row`` (below the horizon)."""
        return self.focal * CAMERA_HEIGHT / (row - self.horizon)


@dataclass
class RoadView:
    """What lies ahead, in the current ego frame (arrays ordered near -> far, ``ROAD_STEP`` apart)."""

    centre: np.ndarray  # [N, 2] lane-centre points
    normal: np.ndarray  # [N, 2] unit left normals at those points
    stop_line: int | None = None  # index into centre where the stop line starts, or None
    obstacle: int | None = None  # index into centre where the obstacle stands, or None


def _visible(points: np.ndarray) -> np.ndarray:
    return points[points[:, 0] > NEAR_CLIP]


def _offset(view: RoadView, lateral: float) -> np.ndarray:
    return view.centre + lateral * view.normal


def _polyline(draw: ImageDraw.ImageDraw, cam: Camera, ground: np.ndarray) -> None:
    ground = _visible(ground)
    if len(ground) < 2:
        return
    pix = cam.project(ground)
    for k in range(len(pix) - 1):
        # Line width shrinks with distance like the painted marking does.
        width = max(1, int(round(cam.focal * MARKING_WIDTH / ground[k, 0])))
        draw.line([tuple(pix[k]), tuple(pix[k + 1])], fill=MARKING, width=width)


def _ground_polygon(draw: ImageDraw.ImageDraw, cam: Camera, left: np.ndarray, right: np.ndarray, fill: tuple) -> None:
    keep = (left[:, 0] > NEAR_CLIP) & (right[:, 0] > NEAR_CLIP)
    if keep.sum() < 2:
        return
    outline = np.concatenate([cam.project(left[keep]), cam.project(right[keep])[::-1]])
    draw.polygon([tuple(p) for p in outline], fill=fill)


def render_front_view(view: RoadView, cam: Camera = Camera()) -> Image.Image:
    """Draw sky, grass, asphalt, lane boundaries, the stop line and the obstacle (far objects
    first, so the obstacle box hides the markings behind it)."""
    img = Image.new("RGB", (cam.width, cam.height), GRASS)
    draw = ImageDraw.Draw(img)
    draw.rectangle([0, 0, cam.width, int(round(cam.horizon))], fill=SKY)
    _ground_polygon(draw, cam, _offset(view, ROAD_HALF_WIDTH), _offset(view, -ROAD_HALF_WIDTH), ASPHALT)
    _polyline(draw, cam, _offset(view, LANE_HALF_WIDTH))
    _polyline(draw, cam, _offset(view, -LANE_HALF_WIDTH))
    if view.stop_line is not None:
        k = int(view.stop_line)
        span = slice(k, k + 2)  # two consecutive points: ROAD_STEP == STOP_LINE_DEPTH deep
        left, right = _offset(view, LANE_HALF_WIDTH)[span], _offset(view, -LANE_HALF_WIDTH)[span]
        _ground_polygon(draw, cam, left, right, MARKING)
        if left[0, 0] > NEAR_CLIP and right[0, 0] > NEAR_CLIP:
            # At a distance 0.5 m of road is under one pixel row: keep the line 2 px thick.
            near = cam.project(np.stack([left[0], right[0]]))
            draw.line([tuple(near[0]), tuple(near[1])], fill=MARKING, width=2)
    if view.obstacle is not None:
        base = view.centre[int(view.obstacle)]
        if base[0] > NEAR_CLIP:
            x, y = base
            half = OBSTACLE_WIDTH / 2.0
            left, right = cam.cx - cam.focal * (y + half) / x, cam.cx - cam.focal * (y - half) / x
            bottom = cam.horizon + cam.focal * CAMERA_HEIGHT / x
            top = cam.horizon + cam.focal * (CAMERA_HEIGHT - OBSTACLE_HEIGHT) / x
            draw.rectangle([left, top, right, bottom], fill=OBSTACLE)
    return img
