"""Student and teacher contexts (paper Eq. 5) and the leak guard.

Contexts are chat messages in the Hugging Face / OpenAI shape: a list of
``{"role": ..., "content": str | [{"type": "image"|"text", ...}]}``. The teacher context is
the student context plus ``<priv>`` + the true future waypoints + ``</priv>`` appended to the
user turn, so it sits after the observation and before the (shared) student response prefix.
"""

from __future__ import annotations

import copy
from typing import Any, Iterable, Sequence

from .trajectory import format_waypoints

PRIV_OPEN = "<priv>"
PRIV_CLOSE = "</priv>"
PRIV_MARKERS = (PRIV_OPEN, PRIV_CLOSE)


class PrivilegedLeakError(ValueError):
    """A student input contains privileged markers (text or token ids)."""


def privileged_text(future, decimals: int = 2) -> str:
    """``<priv>(x1, y1), ..., (x6, y6)</priv>``: the hidden future in the answer format."""
    return f"{PRIV_OPEN}{format_waypoints(future, decimals)}{PRIV_CLOSE}"


def student_messages(prompt_text: str, image: Any = None, system: str | None = None) -> list[dict]:
    """``c^S`` without the response: (image, ego history + task text) as one user turn."""
    content: list[dict] = []
    if image is not None:
        content.append({"type": "image", "image": image})
    content.append({"type": "text", "text": prompt_text})
    messages = [{"role": "system", "content": system}] if system else []
    messages.append({"role": "user", "content": content})
    assert_no_leak(messages)
    return messages


def teacher_messages(student: Sequence[dict], future, decimals: int = 2) -> list[dict]:
    """``c^T``: a copy of the student messages with the privileged future appended to the
    last user turn (Eq. 5). The student messages are left unchanged. Images are shared, not
    copied."""
    assert_no_leak(student)
    messages = [dict(m) for m in student]
    for idx in range(len(messages) - 1, -1, -1):
        if messages[idx].get("role") == "user":
            break
    else:
        raise ValueError("teacher_messages: the student context has no user turn")
    turn = messages[idx]
    content = turn.get("content")
    priv = privileged_text(future, decimals)
    if isinstance(content, str):
        turn["content"] = content + "\n" + priv
    else:
        turn["content"] = [copy.copy(part) for part in content] + [{"type": "text", "text": priv}]
    return messages


def _texts(obj: Any) -> Iterable[str]:
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            if key != "image":
                yield from _texts(value)
    elif isinstance(obj, (list, tuple)):
        for item in obj:
            yield from _texts(item)


def assert_no_leak(student_input: Any, token_ids: Iterable[int] | None = None,
                   privileged_token_ids: Iterable[int] = ()) -> None:
    """Raise :class:`PrivilegedLeakError` if a student input carries privileged markers.

    ``student_input`` may be text, chat messages, or None; ``token_ids`` (any iterable or
    1-D/2-D tensor of ints) is checked against ``privileged_token_ids`` (the ids of the
    marker tokens when the tokenizer has them as added tokens). For tokenizers that split the
    markers into sub-tokens, check the decoded ids as text instead.
    """
    if student_input is not None:
        for text in _texts(student_input):
            for marker in PRIV_MARKERS:
                if marker in text:
                    raise PrivilegedLeakError(f"student context contains the privileged marker {marker!r}")
    forbidden = set(int(i) for i in privileged_token_ids)
    if token_ids is not None and forbidden:
        ids = token_ids.flatten().tolist() if hasattr(token_ids, "flatten") else list(token_ids)
        bad = forbidden.intersection(int(i) for i in ids)
        if bad:
            raise PrivilegedLeakError(f"student token ids contain privileged marker ids {sorted(bad)}")
