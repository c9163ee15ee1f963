"""Prompts: history text format, student/teacher contexts (no leak), SFT targets, corpus."""

import numpy as np
import pytest

from fire_plugin.privileged import PRIV_CLOSE, PRIV_OPEN, assert_no_leak
from fire_plugin.trajectory import format_waypoints, parse_waypoints
from recipe.fire_vla.data.prompts import (
    TASK_TEXT,
    history_text,
    prompt_text,
    reasoning_text,
    sft_target,
    student_context,
    teacher_context,
    text_corpus,
)
from recipe.fire_vla.data.records import DrivingSample
from recipe.fire_vla.data.synthetic import generate_scenes

STRAIGHT = [[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [12, 0]]


def _sample(future=STRAIGHT, current=None, meta=None, history=None):
    history = history or [
        {"t": -1.5, "x": -12.3, "y": 0.1, "v": 8.2},
        {"t": -1.0, "x": -8.0, "y": -0.001},
        {"t": 0.0, "x": 0.0, "y": 0.0, **(current or {"v": 4.0})},
    ]
    return DrivingSample("id", "scene", "/data/img.png", history, np.asarray(future, dtype=float), meta or {})


def test_history_text_format():
    sample = _sample(current={"v": 8.0, "a": -0.5, "yaw_rate": 0.02})
    assert history_text(sample.history).splitlines() == [
        "Ego history (x forward, y left, m):",
        "t=-1.5s: x=-12.30, y=0.10, v=8.20 m/s",
        "t=-1.0s: x=-8.00, y=0.00",  # -0.001 rounds to 0.00, never "-0.00"; no v given
        "t=0.0s: x=0.00, y=0.00, v=8.00 m/s, a=-0.50 m/s2, yaw rate=0.02 rad/s",
    ]
    assert prompt_text(sample).endswith("\n" + TASK_TEXT)
    assert "<answer>" in TASK_TEXT and "0.5 s apart" in TASK_TEXT


def test_student_and_teacher_contexts():
    sample = _sample()
    student = student_context(sample)
    assert student == [
        {
            "role": "user",
            "content": [{"type": "image", "image": "/data/img.png"}, {"type": "text", "text": prompt_text(sample)}],
        }
    ]
    teacher = teacher_context(sample, student)
    assert teacher[-1]["content"][:2] == student[-1]["content"]
    assert teacher[-1]["content"][-1]["text"] == (
        "<priv>(2.00, 0.00), (4.00, 0.00), (6.00, 0.00), (8.00, 0.00), (10.00, 0.00), (12.00, 0.00)</priv>"
    )
    assert len(student[-1]["content"]) == 2  # building the teacher left the student untouched


def test_no_student_context_ever_carries_the_privileged_markers():
    for sample in generate_scenes(3, seed=11):
        student = student_context(sample)
        assert_no_leak(student)
        text = student[-1]["content"][-1]["text"]
        assert PRIV_OPEN not in text and PRIV_CLOSE not in text
        teacher_text = "".join(p["text"] for p in teacher_context(sample)[-1]["content"] if p["type"] == "text")
        assert teacher_text.count(PRIV_OPEN) == 1 and teacher_text.count(PRIV_CLOSE) == 1


def test_sft_target_straight_constant_speed():
    target = sft_target(_sample())
    # Straight path; speed 4.0 now and |(12,0) - (10,0)| / 0.5 = 4.0 at the end.
    assert target == (
        "Road ahead is straight; speed 4.0 m/s, keep speed.\n"
        "<answer>(2.00, 0.00), (4.00, 0.00), (6.00, 0.00), (8.00, 0.00), (10.00, 0.00), "
        "(12.00, 0.00)</answer>"
    )
    np.testing.assert_allclose(parse_waypoints(target), STRAIGHT)


@pytest.mark.parametrize(
    "future, current, meta, expected",
    [
        # Circle R = 10 m: end (10, 10) -> curvature 2 * 10 / (10^2 + 10^2) = 0.1 (sharp, left);
        # last step chord 2 * 10 * sin(7.5 deg) = 2.61 m -> 5.22 m/s, as now.
        (
            [[2.588, 0.341], [5.0, 1.34], [7.071, 2.929], [8.66, 5.0], [9.659, 7.412], [10.0, 10.0]],
            {"v": 5.22},
            {},
            "Road curves sharply left; speed 5.2 m/s, keep speed.",
        ),
        # End (30, -2.4): curvature 2 * -2.4 / (900 + 5.76) = -0.0053 -> gently right (0.004 .. 0.015);
        # last step |(5, -0.73)| = 5.05 m in 0.5 s = 10.1 m/s, over 1 m/s above the current 8.0.
        (
            [[5, -0.07], [10, -0.27], [15, -0.6], [20, -1.07], [25, -1.67], [30, -2.4]],
            {"v": 8.0},
            {},
            "Road curves gently right; speed 8.0 m/s, speed up.",
        ),
        # End (30, -1.8): curvature -3.6 / 903.24 = -0.00399, just under the 0.004 "straight" bound.
        (
            [[5, -0.05], [10, -0.2], [15, -0.45], [20, -0.8], [25, -1.25], [30, -1.8]],
            {"v": 10.0},
            {},
            "Road ahead is straight; speed 10.0 m/s, keep speed.",
        ),
        (
            [[2.5, 0], [4.5, 0], [6.0, 0], [7.0, 0], [7.5, 0], [7.5, 0]],
            {"v": 6.0},
            {"event": "stop_line", "event_distance": 9.2},
            "Road ahead is straight; speed 6.0 m/s, brake to a stop; stop line 9 m ahead.",
        ),
        (
            [[0.0, 0], [0.0, 0], [0.0, 0], [0.0, 0], [0.1, 0], [0.2, 0]],
            {"v": 0.0},
            {"event": "obstacle", "event_distance": 6.4},
            "Ego stays nearly in place; speed 0.0 m/s, stay stopped; obstacle in lane 6 m ahead.",
        ),
        (
            [[3.0, 0], [5.5, 0], [7.5, 0], [9.0, 0], [10.0, 0], [10.5, 0]],
            {"v": 6.0},
            {},
            "Road ahead is straight; speed 6.0 m/s, slow down.",
        ),  # last step 0.5 m -> 1.0 m/s
    ],
)
def test_reasoning_sentences(future, current, meta, expected):
    assert reasoning_text(_sample(future, current, meta)) == expected


def test_speed_without_v_falls_back_to_positions():
    # No "v" anywhere: the last history step (-2, 0) -> (0, 0) in 0.5 s is 4 m/s.
    history = [{"t": -0.5, "x": -2.0, "y": 0.0}, {"t": 0.0, "x": 0.0, "y": 0.0}]
    assert "speed 4.0 m/s" in reasoning_text(_sample(history=history))
    # No past at all (a scene's first nuScenes key frame): the first waypoint, 2 m in 0.5 s.
    assert "speed 4.0 m/s" in reasoning_text(_sample(history=[{"t": 0.0, "x": 0.0, "y": 0.0}]))


def test_answer_has_no_negative_zero():
    future = np.asarray(STRAIGHT, dtype=float)
    future[:, 1] = -0.001
    assert "-0.00" not in sft_target(_sample(future))


def test_text_corpus():
    samples = [_sample(), _sample(meta={"event": "obstacle", "event_distance": 30.0})]
    corpus = list(text_corpus(samples))
    assert len(corpus) == 2 and corpus[0] == prompt_text(samples[0]) + "\n" + sft_target(samples[0])
    assert all(PRIV_OPEN not in text for text in corpus)
    with_priv = list(text_corpus(samples, include_privileged=True))
    assert with_priv[1].count(PRIV_OPEN) == 1 and "obstacle in lane 30 m ahead" in with_priv[1]


def test_one_waypoint_formatter_for_the_hint_the_answer_and_the_sft_target():
    # -0.001 rounds to zero: "0.00", never "-0.00"; 7.245 is 7.24500000000000010658... in binary, so
    # correctly rounded it is 7.25 (np.round gives 7.24); -10.395 is -10.39499999... -> -10.39.
    future = [[2.0, -0.001], [4.0, -0.004], [6.0, 7.245], [8.0, -10.395], [10.0, 0.0], [12.0, -0.0]]
    sample = _sample(future)
    hint = teacher_context(sample)[-1]["content"][-1]["text"]
    target = sft_target(sample)
    answer = target[target.index("<answer>") + len("<answer>") : target.index("</answer>")]
    assert answer == "(2.00, 0.00), (4.00, 0.00), (6.00, 7.25), (8.00, -10.39), (10.00, 0.00), (12.00, 0.00)"
    assert hint == f"<priv>{answer}</priv>" and format_waypoints(future) == answer
    assert history_text([{"t": -0.04, "x": -0.004, "y": 7.245}]).splitlines()[1] == "t=0.0s: x=0.00, y=7.25"
