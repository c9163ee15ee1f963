"""Eq. 5 contexts and the leak guard."""

import pytest
import torch

from fire_plugin.privileged import (PrivilegedLeakError, assert_no_leak, privileged_text,
                                    student_messages, teacher_messages)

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
