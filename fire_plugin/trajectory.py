"""Waypoint answers: the `<answer>` span rules, parsing, formatting and the answer-token mask.

The rules (paper Sec. 3.4 and Appendix B "Privileged self-distillation"; docs/design.md, "Conventions"):

* tags are literal and case-sensitive: ``<answer>`` / ``</answer>``;
* exactly one opening tag, else no span;
* two or more closing tags, or a single closing tag before the opening one, give no span;
* no closing tag is the *truncated* case: the span runs to the end of the text (a cut-off
  ``</ans`` is content). It is eligible for the PSD mask but format-invalid for the reward;
* whitespace-only content (``str.strip``) gives no span. The span is the raw content.

A waypoint is ``(x, y)`` or ``[x, y]`` (matching brackets, one comma, Python float syntax for
each value). Every bracketed group inside the answer must be such a pair and there must be
exactly ``num_points`` of them, all finite and within ``MAX_ABS_COORDINATE``, for the answer to
parse. One outer list ``[...]`` around all the pairs (the JSON form ``[[x, y], ...]``) is allowed;
any other bracket left over (nesting, a second list, an unbalanced bracket) makes it invalid.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
import torch

OPEN_TAG = "<answer>"
CLOSE_TAG = "</answer>"
#: Largest |coordinate| a parsed answer may hold (inclusive). 10^6 m (1,000 km) is no waypoint of
#: any task, and the bound keeps every squared error finite (``1e154`` is finite, its error is not).
MAX_ABS_COORDINATE = 1e6

# A bracketed group with no nested brackets; its content is validated separately so that
# malformed groups (`(x y)`, 3-tuples, `(x, y]`) make the whole answer invalid instead of
# being skipped silently.
_GROUP = re.compile(r"[\(\[][^\(\)\[\]]*[\)\]]")
_BRACKETS = "()[]"


def _span_bounds(text: str) -> tuple[int, int, bool] | None:
    """(start, end, closed) of the raw answer content, or None under the span rules."""
    if not isinstance(text, str) or text.count(OPEN_TAG) != 1:
        return None
    open_at = text.index(OPEN_TAG)
    start = open_at + len(OPEN_TAG)
    n_close = text.count(CLOSE_TAG)
    if n_close >= 2:
        return None
    if n_close == 1:
        close_at = text.index(CLOSE_TAG)
        if close_at < start:
            return None
        end, closed = close_at, True
    else:
        end, closed = len(text), False
    if not text[start:end].strip():
        return None
    return start, end, closed


def answer_span(text: str) -> tuple[int, int] | None:
    """Character span ``(start, end)`` of the answer content, or None (rules in the module doc).

    A truncated answer (no closing tag) returns a span that runs to the end of the text: it is
    the "safe truncated-response case" that still contributes PSD tokens (paper App. B).
    """
    bounds = _span_bounds(text)
    return None if bounds is None else (bounds[0], bounds[1])


def is_closed_answer(text: str) -> bool:
    """True when the text has a usable span that is closed by ``</answer>``."""
    bounds = _span_bounds(text)
    return bounds is not None and bounds[2]


def plausible_points(points) -> bool:
    """True when every coordinate is finite and ``|v| <= MAX_ABS_COORDINATE`` (nan/inf fail)."""
    return bool(np.all(np.abs(np.asarray(points, dtype=np.float64)) <= MAX_ABS_COORDINATE))


def _parse_value(token: str) -> float | None:
    token = token.strip()
    if not token:
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _only_an_outer_list(content: str, groups: list[re.Match]) -> bool:
    """True when the brackets outside the innermost groups are none, or one ``[`` before the
    first group and one ``]`` after the last (an outer list around all the pairs); anything else
    left over is nesting, a second list or an unbalanced bracket."""
    masked = _GROUP.sub(lambda m: " " * len(m.group(0)), content)  # same length: positions hold
    stray = [(i, ch) for i, ch in enumerate(masked) if ch in _BRACKETS]
    if not stray:
        return True
    if len(stray) != 2 or not groups:
        return False
    (open_at, opening), (close_at, closing) = stray
    return opening == "[" and closing == "]" and open_at < groups[0].start() and close_at >= groups[-1].end()


def parse_points(content: str, num_points: int, dim: int = 2) -> np.ndarray | None:
    """Parse exactly ``num_points`` bracketed ``dim``-tuples from answer content, else None."""
    points = []
    matches = list(_GROUP.finditer(content))
    if not _only_an_outer_list(content, matches):
        return None
    for match in matches:
        group = match.group(0)
        if (group[0], group[-1]) not in (("(", ")"), ("[", "]")):
            return None
        parts = group[1:-1].split(",")
        if len(parts) != dim:
            return None
        values = [_parse_value(p) for p in parts]
        if any(v is None for v in values):
            return None
        points.append(values)
    if len(points) != num_points:
        return None
    arr = np.asarray(points, dtype=np.float64).reshape(num_points, dim)
    return arr if plausible_points(arr) else None


def parse_waypoints(text: str, num_points: int = 6, dim: int = 2) -> np.ndarray | None:
    """Waypoints ``[num_points, dim]`` from the single closed ``<answer>`` span, or None.

    None when the span is missing, ambiguous or truncated, when the number of pairs differs
    from ``num_points``, when any bracketed group is not a pair, or when a value is not finite
    (nan, inf and overflowing literals such as ``1e999``) or beyond ``MAX_ABS_COORDINATE``
    (``1e200``). Used by the Eq. 1 reward.
    """
    bounds = _span_bounds(text)
    if bounds is None or not bounds[2]:
        return None
    start, end, _ = bounds
    return parse_points(text[start:end], num_points, dim)


def format_number(value: float, decimals: int = 2) -> str:
    """``value`` with ``decimals`` decimals, correctly rounded from its binary value (Python's
    format, not ``np.round``, which differs for e.g. 7.245); a value that rounds to zero prints
    without a sign (never ``-0.00``). Every number the model reads or is taught goes through here."""
    text = f"{float(value):.{decimals}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def format_waypoints(points: np.ndarray | Sequence[Sequence[float]], decimals: int = 2) -> str:
    """``(x1, y1), ..., (xn, yn)`` with :func:`format_number`: the one waypoint format of the
    answer, the SFT targets and the privileged hint."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"format_waypoints: expected an array [num_points, dim], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("format_waypoints: waypoints contain non-finite values")
    return ", ".join("(" + ", ".join(format_number(v, decimals) for v in row) + ")" for row in arr)


def format_answer(points, decimals: int = 2) -> str:
    """``<answer>`` + :func:`format_waypoints` + ``</answer>``."""
    return f"{OPEN_TAG}{format_waypoints(points, decimals)}{CLOSE_TAG}"


def answer_token_mask(offsets, span: tuple[int, int] | None) -> torch.Tensor:
    """Bool mask ``[T]``: tokens whose character range overlaps the answer content span.

    ``offsets`` are per-token ``(start, end)`` character offsets into the decoded response
    text (a list of pairs or an integer tensor ``[T, 2]``). A token is in when
    ``start < span_end and end > span_start``; zero-width tokens (special tokens) never are.
    ``span=None`` (no usable answer) gives an all-False mask: that response has ``N_{i,g}=0``
    in Eq. 7.
    """
    off = torch.as_tensor(offsets, dtype=torch.long)
    if off.numel() == 0:
        return torch.zeros(0, dtype=torch.bool)
    if off.ndim != 2 or off.shape[1] != 2:
        raise ValueError(f"answer_token_mask: offsets must be [T, 2], got shape {tuple(off.shape)}")
    if span is None:
        return torch.zeros(off.shape[0], dtype=torch.bool)
    s, e = span
    return (off[:, 0] < e) & (off[:, 1] > s) & (off[:, 1] > off[:, 0])
