"""Eq. 5 contexts and the leak guard."""

import pytest
import torch

from fire_plugin.privileged import (PrivilegedLeakError, assert_no_leak, forbidden_content, privileged_text,
                                    student_messages, teacher_messages)
from fire_plugin.trajectory import format_waypoints

FUTURE = [[1, 0], [2, 0.5], [3, 1], [4, 1.5], [5, 2], [6, 2.5]]


def test_teacher_context_is_student_plus_priv():
    image = object()
    student = student_messages("history text", image=image)
    teacher = teacher_messages(student, FUTURE)
    assert student[-1]["content"][:2] == teacher[-1]["content"][:2]
    assert teacher[-1]["content"][0]["image"] is image          # same observation
    priv = teacher[-1]["content"][-1]["text"]
    assert priv == "<priv>(1.00, 0.00), (2.00, 0.50), (3.00, 1.00), (4.00, 1.50), " \
                   "(5.00, 2.00), (6.00, 2.50)</priv>"
    assert priv == privileged_text(FUTURE)
    assert len(student[-1]["content"]) == 2                      # student left unchanged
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
    split = [{"role": "user", "content": [{"type": "text", "text": "go <pr"},
                                          {"type": "text", "text": "iv>(1.00, 0.00)</pr"},
                                          {"type": "text", "text": "iv> now"}]}]
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        assert_no_leak(split)
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        teacher_messages(split, FUTURE)
    hidden = [{"role": "user", "content": [{"type": "image", "image": "<priv>(1, 2)</priv>"},
                                           {"type": "text", "text": "obs"}]}]
    with pytest.raises(PrivilegedLeakError, match="<priv>"):
        assert_no_leak(hidden)
    # role/type labels are not content: "type" between two halves does not hide a marker
    assert_no_leak([{"role": "user", "content": [{"type": "text", "text": "a"}, {"type": "image", "image": None}]}])


def test_leak_guard_forbids_the_samples_formatted_future():
    forbidden = forbidden_content(FUTURE)
    assert forbidden == ("<priv>", "</priv>", "(1.00, 0.00), (2.00, 0.50), (3.00, 1.00), (4.00, 1.50), "
                                              "(5.00, 2.00), (6.00, 2.50)")
    leaky = student_messages("history; the answer is " + format_waypoints(FUTURE) + ".")
    with pytest.raises(PrivilegedLeakError, match="privileged future"):
        assert_no_leak(leaky, forbidden=forbidden)
    assert_no_leak(student_messages("history"), forbidden=forbidden)
    assert forbidden_content() == ("<priv>", "</priv>")


def test_leak_guard_matches_marker_token_sequences():
    # Qwen2.5 splits "<priv>" into "<" (27) "priv" (11887) ">" (29) and "</priv>" into "</" (522) "priv" ">"
    marker_ids = [(27, 11887, 29), (522, 11887, 29)]
    with pytest.raises(PrivilegedLeakError, match="ids"):
        assert_no_leak(None, token_ids=torch.tensor([[5, 6, 7, 8], [9, 27, 11887, 29]]), privileged_token_ids=marker_ids)
    with pytest.raises(PrivilegedLeakError, match="ids"):
        assert_no_leak(None, token_ids=[1, 522, 11887, 29], privileged_token_ids=marker_ids)
    assert_no_leak(None, token_ids=[27, 11887, 5, 29, 11887, 29], privileged_token_ids=marker_ids)
    with pytest.raises(PrivilegedLeakError, match="ids"):   # single ids mix with sequences
        assert_no_leak(None, token_ids=[3, 900], privileged_token_ids=[900, (27, 11887, 29)])
