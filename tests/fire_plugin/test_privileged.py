"""Eq. 5 contexts and the leak guard."""

import json

import pytest
import torch

from fire_plugin.privileged import (
    FutureValues,
    PrivilegedLeakError,
    assert_no_leak,
    forbidden_content,
    privileged_text,
    student_messages,
    teacher_messages,
)
from fire_plugin.trajectory import format_waypoints

FUTURE = [[1, 0], [2, 0.5], [3, 1], [4, 1.5], [5, 2], [6, 2.5]]


def test_teacher_context_is_student_plus_priv():
    image = object()
    student = student_messages("history text", image=image)
    teacher = teacher_messages(student, FUTURE)
    assert student[-1]["content"][:2] == teacher[-1]["content"][:2]
    assert teacher[-1]["content"][0]["image"] is image  # same observation
    priv = teacher[-1]["content"][-1]["text"]
    assert priv == "<priv>(1.00, 0.00), (2.00, 0.50), (3.00, 1.00), (4.00, 1.50), (5.00, 2.00), (6.00, 2.50)</priv>"
    assert priv == privileged_text(FUTURE)
    assert len(student[-1]["content"]) == 2  # student left unchanged
    assert_no_leak(student)
    with pytest.raises(PrivilegedLeakError):
        assert_no_leak(teacher)


def test_string_content_and_system_turn():
    student = student_messages("obs", system="You are a driver.")
    student[-1]["content"] = "obs"
    teacher = teacher_messages(student, FUTURE)
    assert teacher[0] == {"role": "system", "content": "You are a driver."}
    assert teacher[-1]["content"].startswith("obs\n<priv>(1.00, 0.00)")


def test_leak_guard_text_and_ids():
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        student_messages("the future is <priv>(1, 2)</priv>")
    with pytest.raises(PrivilegedLeakError, match="</priv>"):
        assert_no_leak("closing only </priv>")
    with pytest.raises(PrivilegedLeakError, match="ids"):
        assert_no_leak(None, token_ids=torch.tensor([[5, 7, 901]]), privileged_token_ids=[900, 901])
    assert_no_leak("clean", token_ids=[5, 7], privileged_token_ids=[900, 901])
    with pytest.raises(ValueError, match="user turn"):
        teacher_messages([{"role": "system", "content": "x"}], FUTURE)


def test_leak_guard_joins_split_markers_and_reads_image_keys():
    split = [
        {
            "role": "user",
            "content": [
                {"type": "text", "text": "go <pr"},
                {"type": "text", "text": "iv>(1.00, 0.00)</pr"},
                {"type": "text", "text": "iv> now"},
            ],
        }
    ]
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        assert_no_leak(split)
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        teacher_messages(split, FUTURE)
    hidden = [
        {
            "role": "user",
            "content": [{"type": "image", "image": "<priv>(1, 2)</priv>"}, {"type": "text", "text": "obs"}],
        }
    ]
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        assert_no_leak(hidden)
    # role/type labels are not content: "type" between two halves does not hide a marker
    assert_no_leak([{"role": "user", "content": [{"type": "text", "text": "a"}, {"type": "image", "image": None}]}])


def test_leak_guard_forbids_the_samples_formatted_future():
    forbidden = forbidden_content(FUTURE)
    assert forbidden[:3] == (
        "<priv>",
        "</priv>",
        "(1.00, 0.00), (2.00, 0.50), (3.00, 1.00), (4.00, 1.50), (5.00, 2.00), (6.00, 2.50)",
    )
    assert forbidden[3] == FutureValues.of(FUTURE)  # and by value (next test)
    leaky = student_messages("history; the answer is " + format_waypoints(FUTURE) + ".")
    with pytest.raises(PrivilegedLeakError, match="privileged future"):
        assert_no_leak(leaky, forbidden=forbidden)
    assert_no_leak(student_messages("history"), forbidden=forbidden)
    assert forbidden_content() == ("<priv>", "</priv>")


def test_leak_guard_matches_marker_token_sequences():
    # Qwen2.5 splits "<priv>" into "<" (27) "priv" (11887) ">" (29) and "</priv>" into "</" (522) "priv" ">"
    marker_ids = [(27, 11887, 29), (522, 11887, 29)]
    with pytest.raises(PrivilegedLeakError, match="ids"):
        assert_no_leak(
            None, token_ids=torch.tensor([[5, 6, 7, 8], [9, 27, 11887, 29]]), privileged_token_ids=marker_ids
        )
    with pytest.raises(PrivilegedLeakError, match="ids"):
        assert_no_leak(None, token_ids=[1, 522, 11887, 29], privileged_token_ids=marker_ids)
    assert_no_leak(None, token_ids=[27, 11887, 5, 29, 11887, 29], privileged_token_ids=marker_ids)
    with pytest.raises(PrivilegedLeakError, match="ids"):  # single ids mix with sequences
        assert_no_leak(None, token_ids=[3, 900], privileged_token_ids=[900, (27, 11887, 29)])


FUTURE_VALUES = [[1.234, 0.05], [2.5, -0.1], [3.75, 0.2], [5.0, 0.31], [6.2, 0.4], [7.5, 0.52]]
_XY = [(x, y) for x, y in FUTURE_VALUES]
# Issue 22, case 7: each spelling of the future that the exact-string guard let through
SPELLINGS = {
    "1 decimal": ", ".join(f"({x:.1f}, {y:.1f})" for x, y in _XY),
    "3 decimals": ", ".join(f"({x:.3f}, {y:.3f})" for x, y in _XY),
    "full repr": ", ".join(f"({x!r}, {y!r})" for x, y in _XY),
    "[x, y]": ", ".join(f"[{x:.2f}, {y:.2f}]" for x, y in _XY),
    "JSON list": json.dumps(FUTURE_VALUES),
    "scientific": ", ".join(f"({x:.3e}, {y:.3e})" for x, y in _XY),
    "bare numbers": " ".join(f"{x:.2f} {y:.2f}" for x, y in _XY),
    "(x,y) without spaces": ",".join(f"({x:.2f},{y:.2f})" for x, y in _XY),
    "newlines": "\n".join(f"{x:.2f}\n{y:.2f}" for x, y in _XY),
    "non-breaking spaces": "\u00a0".join(f"({x:.2f},\u00a0{y:.2f})" for x, y in _XY),
    "swapped (y, x)": ", ".join(f"({y:.2f}, {x:.2f})" for x, y in _XY),
    "5 of the 6 waypoints": ", ".join(f"({x:.2f}, {y:.2f})" for x, y in _XY[:5]),
    "the last 5": ", ".join(f"({x:.2f}, {y:.2f})" for x, y in _XY[1:]),
}


@pytest.mark.parametrize("spelling", sorted(SPELLINGS))
def test_leak_guard_finds_the_future_by_value_in_any_spelling(spelling):
    leaky = student_messages(f"Ego history: t=-0.5s: x=-2.40, y=0.00. Hint: {SPELLINGS[spelling]}. Plan.")
    with pytest.raises(PrivilegedLeakError, match="privileged future"):
        assert_no_leak(leaky, forbidden=forbidden_content(FUTURE_VALUES))


def test_leak_guard_by_value_leaves_other_numbers_alone():
    forbidden = forbidden_content(FUTURE_VALUES)
    near_miss = ", ".join(f"({x + 0.02:.2f}, {y:.2f})" for x, y in _XY)  # off by more than the rounding
    four = ", ".join(f"({x:.2f}, {y:.2f})" for x, y in _XY[:4])  # 4 of 6: below the threshold
    interleaved = " ".join(f"t={t}: x={x:.2f}, y={y:.2f}, v=3.00" for t, (x, y) in enumerate(_XY))
    for text in (near_miss, four, interleaved, "x1 y1 x2 y2 step3 1.234"):
        assert_no_leak(student_messages(text), forbidden=forbidden)
    # a standing ego: "stays put" is what its own history says too
    still = [[0.0, 0.0]] * 6
    assert_no_leak(student_messages(", ".join(["0.00, 0.00"] * 6)), forbidden=forbidden_content(still)[3:])
