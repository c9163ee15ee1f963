"""Student and teacher contexts (paper Eq. 5) and the leak guard.

Contexts are chat messages in the Hugging Face / OpenAI shape: a list of
``{"role": ..., "content": str | [{"type": "image"|"text", ...}]}``. The teacher context is
the student context plus ``<priv>`` + the true future waypoints + ``</priv>`` appended to the
user turn, so it sits after the observation and before the (shared) student response prefix.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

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


# A number as text: signs, decimals, exponents; not the digits of a word ("x1", "step2").
_NUMBER = re.compile(r"(?<![\w.])[-+]?(\d+(?:\.(\d*))?|\.(\d+))(?:[eE]([-+]?\d+))?")


def _numbers(text: str) -> list[tuple[float, float]]:
    """``(value, tolerance)`` of every number in ``text``, in order; the tolerance is half a unit
    of the last printed digit (``1.2`` -> 0.05, ``1.234e1`` -> 0.0005, ``3`` -> 0.5)."""
    out = []
    for m in _NUMBER.finditer(text):
        digits = len(m.group(2) or m.group(3) or "")
        exponent = int(m.group(4) or 0)
        value = float(m.group(0))
        if math.isfinite(value):
            out.append((value, 0.5 * 10.0 ** (exponent - digits) * (1 + 1e-9) + 1e-12))
    return out


@dataclass(frozen=True)
class FutureValues:
    """A sample's future, recognised by value: it is in a text when ``min_points`` or more
    consecutive waypoints appear there as consecutive numbers, in either coordinate order, each
    equal to the true coordinate at the precision it is printed with. So any notation counts (1 or
    3 decimals, full repr, ``[x, y]``, a JSON list, exponents, bare numbers, any separators), as
    does ``(y, x)`` or the first five of six. A run of one repeated point is not counted: "the ego
    stays put" is also what its own history says, and the history is the student's to read."""

    points: tuple[tuple[float, ...], ...]
    min_points: int

    @classmethod
    def of(cls, future) -> FutureValues:
        points = tuple(tuple(float(v) for v in p) for p in (future.tolist() if hasattr(future, "tolist") else future))
        return cls(points, max(2, len(points) - 1))

    def found_in(self, text: str) -> bool:
        numbers = _numbers(text)
        for order in (slice(None), slice(None, None, -1)):  # (x, y) and (y, x)
            for first in range(len(self.points) - self.min_points + 1):
                window = self.points[first:]
                if len(set(window[: self.min_points])) < 2:
                    continue
                wanted = [v for p in window for v in p[order]]
                need = self.min_points * len(self.points[0])
                for start in range(len(numbers) - need + 1):
                    if all(abs(numbers[start + i][0] - wanted[i]) <= numbers[start + i][1] for i in range(need)):
                        return True
        return False

    def __str__(self) -> str:
        return f"the sample's future waypoints, as numbers ({len(self.points)} points)"


def forbidden_content(future=None, decimals: int = 2) -> tuple:
    """What a student input must never hold: the markers and, given the sample's ground truth,
    its waypoints, both as the teacher's hint writes them and by value (:class:`FutureValues`)."""
    if future is None:
        return PRIV_MARKERS
    return PRIV_MARKERS + (format_waypoints(future, decimals), FutureValues.of(future))


def _texts(obj: Any) -> Iterable[str]:
    """Every string of a student input, in rendering order: message contents, text parts, and
    whatever sits under any other key (an ``"image"`` key included). Only the ``role`` and
    ``type`` labels are left out, so the joined texts are what a template concatenates."""
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            if key not in ("role", "type"):
                yield from _texts(value)
    elif isinstance(obj, (list, tuple)):
        for item in obj:
            yield from _texts(item)


def _id_rows(token_ids) -> list[list[int]]:
    ids = token_ids.tolist() if hasattr(token_ids, "tolist") else list(token_ids)
    if ids and isinstance(ids[0], (list, tuple)):
        return [[int(i) for i in row] for row in ids]
    return [[int(i) for i in ids]]


def _contains(row: list[int], seq: tuple[int, ...]) -> bool:
    n = len(seq)
    return any(row[i] == seq[0] and tuple(row[i : i + n]) == seq for i in range(len(row) - n + 1))


def assert_no_leak(
    student_input: Any,
    token_ids: Iterable[int] | None = None,
    privileged_token_ids: Iterable[int | Sequence[int]] = (),
    forbidden: Iterable[str] = (),
) -> None:
    """Raise :class:`PrivilegedLeakError` if a student input carries privileged content.

    ``student_input`` (text, chat messages, or None): the markers and each ``forbidden`` string
    (e.g. :func:`forbidden_content` of the sample) must not occur in its strings joined in order,
    so a marker split over text parts (``<pr`` + ``iv>``) is caught, as is text under an
    ``"image"`` key. ``token_ids`` (ids, rows of ids, a 1-D/2-D tensor): no row may contain one of
    ``privileged_token_ids``, each an id or a sequence of ids (``<``, ``priv``, ``>`` for a
    tokenizer that splits the markers). In context a tokenizer may merge a marker's edges with
    its neighbours (``.<``), so also check the decoded ids as text (what the recipe does).
    """
    if student_input is not None:
        text = "".join(_texts(student_input))
        for item in PRIV_MARKERS + tuple(f for f in forbidden if f not in PRIV_MARKERS):
            if isinstance(item, FutureValues):
                if item.found_in(text):
                    raise PrivilegedLeakError(f"student context contains the sample's privileged future: {item}")
            elif item and item in text:
                what = "privileged marker" if item in PRIV_MARKERS else "sample's privileged future"
                raise PrivilegedLeakError(f"student context contains the {what} {item!r}")
    sequences = [tuple(int(i) for i in s) if isinstance(s, (list, tuple)) else (int(s),) for s in privileged_token_ids]
    sequences = [s for s in sequences if s]
    if token_ids is not None and sequences:
        for row in _id_rows(token_ids):
            bad = [s for s in sequences if _contains(row, s)]
            if bad:
                raise PrivilegedLeakError(f"student token ids contain the privileged marker ids {bad}")
