"""The reaching task's camera image, drawn with PIL (deterministic: same inputs, same pixels).

One square image, two fixed orthographic views of the table in the robot base frame (x forward,
y left, z up, metres):

* top two thirds: the table seen from above, forward (+x) up and left (+y) to the left, with every
  block as a filled square and the end effector as a ring;
* bottom third: the table seen from the robot (looking along +x), left (+y) to the left and up
  (+z) up, blocks as rectangles as tall as they are (nearer ones drawn over farther ones) and the
  end effector at its height.

Together they carry what the text does not: where the named block is and how tall it is.
"""

from __future__ import annotations

from dataclasses import dataclass

from PIL import Image, ImageDraw

TABLE_X = (0.15, 0.75)  # m, forward range shown in the top view
TABLE_Y = (-0.35, 0.35)  # m, lateral range shown in both views
Z_RANGE = (0.0, 0.40)  # m, height range shown in the front view

FLOOR = (60, 60, 70)
TABLE = (170, 130, 90)
WALL = (205, 210, 220)
EDGE = (40, 40, 40)
END_EFFECTOR = (20, 20, 20)
COLOURS = {"red": (210, 40, 40), "green": (40, 170, 60), "blue": (40, 90, 220), "yellow": (230, 200, 30)}


@dataclass(frozen=True)
class Block:
    colour: str  # a key of COLOURS
    x: float  # centre on the table, m
    y: float
    size: float  # side of the square footprint, m
    height: float  # m


def _col(y: float, width: int) -> float:
    """Column of lateral position ``y`` (left = +y drawn on the left)."""
    return (TABLE_Y[1] - y) / (TABLE_Y[1] - TABLE_Y[0]) * (width - 1)


def render_table_view(blocks: list[Block], end_effector, size: int = 112) -> Image.Image:
    """The two-view image of ``blocks`` and the end effector at ``(x, y, z)``, ``size`` x ``size``."""
    img = Image.new("RGB", (size, size), FLOOR)
    draw = ImageDraw.Draw(img)
    top_h = round(size * 2 / 3)
    front_h = size - top_h
    px_per_m = (size - 1) / (TABLE_Y[1] - TABLE_Y[0])

    def row_top(x: float) -> float:  # forward = up
        return (TABLE_X[1] - x) / (TABLE_X[1] - TABLE_X[0]) * (top_h - 1)

    def row_front(z: float) -> float:  # up = up, inside the bottom band
        return top_h + (Z_RANGE[1] - z) / (Z_RANGE[1] - Z_RANGE[0]) * (front_h - 1)

    # top view
    draw.rectangle([0, 0, size - 1, top_h - 1], fill=TABLE)
    for b in blocks:
        half = b.size / 2
        draw.rectangle(
            [_col(b.y + half, size), row_top(b.x + half), _col(b.y - half, size), row_top(b.x - half)],
            fill=COLOURS[b.colour],
            outline=EDGE,
        )
    ex, ey, ez = (float(v) for v in end_effector)
    r = max(2.0, 0.02 * px_per_m)
    c, w = _col(ey, size), row_top(ex)
    draw.ellipse([c - r, w - r, c + r, w + r], outline=END_EFFECTOR, width=max(1, size // 56))
    # front view: wall, table edge at z = 0, blocks far to near
    draw.rectangle([0, top_h, size - 1, size - 1], fill=WALL)
    draw.line([0, row_front(0.0), size - 1, row_front(0.0)], fill=EDGE, width=max(1, size // 56))
    for b in sorted(blocks, key=lambda b: -b.x):
        half = b.size / 2
        draw.rectangle(
            [_col(b.y + half, size), row_front(b.height), _col(b.y - half, size), row_front(0.0)],
            fill=COLOURS[b.colour],
            outline=EDGE,
        )
    h = row_front(ez)
    draw.ellipse([c - r, h - r, c + r, h + r], fill=END_EFFECTOR)
    return img
