"""Prompt builder for the driving task: student / teacher chat messages and SFT targets.

Student (paper Sec. 3.1, Eq. 5 ``c^S``): the front image + an ego-history text + the task text.
Teacher (``c^T``): the same + ``<priv>`` future ``</priv>`` (built by ``fire_plugin.privileged``).
SFT target: one short reasoning sentence derived from the sample (road curvature, speed trend,
stop line / obstacle) and the ground-truth ``<answer>`` with two decimals. Prompts stay short: the
CPU demo's tiny model reads them.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from fire_plugin.privileged import privileged_text, student_messages, teacher_messages
from fire_plugin.trajectory import format_answer, format_number

from .records import WAYPOINT_DT, DrivingSample

HISTORY_HEADER = "Ego history (x forward, y left, m):"
TASK_TEXT = (
    "Reason briefly about the road, speed and obstacles, then give the next 6 ego waypoints "
    "(x forward, y left, m, 0.5 s apart) as <answer>(x1, y1), ..., (x6, y6)</answer>."
)
EVENT_WORDS = {"stop_line": "stop line", "obstacle": "obstacle in lane"}


_num = format_number  # tiny negatives never print as "-0.00"


def history_text(history: list[dict]) -> str:
    """One compact line per past state, oldest first, e.g. ``t=-1.5s: x=-12.30, y=0.10, v=8.20 m/s``;
    the current state (last) also gives acceleration and yaw rate when known."""
    lines = [HISTORY_HEADER]
    for k, state in enumerate(history):
        line = f"t={_num(state['t'], 1)}s: x={_num(state['x'])}, y={_num(state['y'])}"
        if "v" in state:
            line += f", v={_num(state['v'])} m/s"
        if k == len(history) - 1:
            if "a" in state:
                line += f", a={_num(state['a'])} m/s2"
            if "yaw_rate" in state:
                line += f", yaw rate={_num(state['yaw_rate'])} rad/s"
        lines.append(line)
    return "\n".join(lines)


def prompt_text(sample: DrivingSample) -> str:
    """The student's text: ego history + task (the image goes in its own message part)."""
    return history_text(sample.history) + "\n" + TASK_TEXT


def student_context(sample: DrivingSample, image: Any = None, system: str | None = None) -> list[dict]:
    """Student messages; ``image`` defaults to ``sample.image`` (a path or a PIL image)."""
    return student_messages(prompt_text(sample), image=sample.image if image is None else image, system=system)


def teacher_context(sample: DrivingSample, student: list[dict] | None = None) -> list[dict]:
    """Teacher messages: the student messages + the privileged future (Eq. 5 ``c^T``)."""
    return teacher_messages(student if student is not None else student_context(sample), sample.future)


def _current_speed(sample: DrivingSample) -> float:
    current = sample.current
    if "v" in current:
        return current["v"]
    if len(sample.history) >= 2:
        prev = sample.history[-2]
        return float(np.hypot(prev["x"], prev["y"])) / (current["t"] - prev["t"])
    return float(np.hypot(*np.asarray(sample.future)[0])) / WAYPOINT_DT


def reasoning_text(sample: DrivingSample) -> str:
    """A one-sentence rationale derived from the sample: curvature of the true path, speed trend
    (current speed vs the speed over the last future step), and a stop line / obstacle in view."""
    future = np.asarray(sample.future, dtype=np.float64)
    end = future[-1]
    reach = float(np.hypot(*end))
    if reach < 2.0:
        road = "Ego stays nearly in place"
    else:
        curvature = 2.0 * end[1] / reach**2  # circle through the origin tangent to x, through the end
        side = "left" if curvature > 0 else "right"
        if abs(curvature) < 0.004:
            road = "Road ahead is straight"
        else:
            road = f"Road curves {'gently' if abs(curvature) < 0.015 else 'sharply'} {side}"
    v_now = _current_speed(sample)
    v_end = float(np.hypot(*(future[-1] - future[-2]))) / WAYPOINT_DT
    if v_now < 0.5 and v_end < 0.5:
        trend = "stay stopped"
    elif v_end < 0.5:
        trend = "brake to a stop"
    elif v_end - v_now > 1.0:
        trend = "speed up"
    elif v_end - v_now < -1.0:
        trend = "slow down"
    else:
        trend = "keep speed"
    sentence = f"{road}; speed {_num(v_now, 1)} m/s, {trend}"
    event = sample.meta.get("event")
    if event in EVENT_WORDS:
        distance = sample.meta.get("event_distance")
        where = f" {int(round(distance))} m ahead" if distance is not None else " ahead"
        sentence += f"; {EVENT_WORDS[event]}{where}"
    return sentence + "."


def sft_target(sample: DrivingSample) -> str:
    """The SFT response: reasoning sentence, newline, ``<answer>`` with two decimals (the same
    waypoint text as the teacher's privileged hint: ``format_waypoints``)."""
    return reasoning_text(sample) + "\n" + format_answer(sample.future, decimals=2)


def text_corpus(records: Iterable[DrivingSample], include_privileged: bool = False) -> Iterator[str]:
    """Prompt text + SFT target per sample (e.g. to train a small BPE tokenizer); with
    ``include_privileged`` the teacher's ``<priv>`` line sits between them, as the teacher sees it."""
    for sample in records:
        parts = [prompt_text(sample)]
        if include_privileged:
            parts.append(privileged_text(sample.future))
        parts.append(sft_target(sample))
        yield "\n".join(parts)
