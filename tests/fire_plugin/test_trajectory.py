"""Answer-span rules, waypoint parsing and the answer-token mask (docs/design.md, "Conventions")."""

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fire_plugin.reward import compute_score, trajectory_reward
from fire_plugin.trajectory import (
    MAX_ABS_COORDINATE,
    answer_span,
    answer_token_mask,
    format_answer,
    format_waypoints,
    is_closed_answer,
    parse_waypoints,
)

SIX = "(1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)"
SIX_ARR = np.array([[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]], dtype=float)


# ---- answer_span: the masking rules -------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("ab<answer>xy</answer>cd", (10, 12)),  # closed: raw content between tags
        ("<answer> x </answer>", (8, 11)),  # raw content keeps its spaces
        ("r <answer>xy", (10, 12)),  # truncated: runs to the end
        ("<answer>xy</ans", (8, 15)),  # cut-off closing tag is content
        ("<answer>a<answer>b</answer>", None),  # two opening tags
        ("<answer>a</answer>b</answer>", None),  # two closing tags
        ("</answer>x<answer>y", None),  # closing before opening
        ("no tags at all", None),
        ("<answer>   \n\t</answer>", None),  # whitespace-only content
        ("<answer>", None),  # truncated and empty
        ("<ANSWER>x</ANSWER>", None),  # tags are case-sensitive
        ("", None),
    ],
)
def test_answer_span_rules(text, expected):
    assert answer_span(text) == expected


def test_truncated_span_is_not_closed():
    assert is_closed_answer("<answer>x</answer>")
    assert not is_closed_answer("<answer>x")
    assert not is_closed_answer("nothing")


# ---- parse_waypoints: at least 20 answer strings -------------------------------------------

VALID = [
    (f"reasoning <answer>{SIX}</answer>", SIX_ARR),
    (f"<answer>{SIX.replace('(', '[').replace(')', ']')}</answer>", SIX_ARR),  # [x, y]
    (f"<answer>{SIX}</answer> trailing text after the span", SIX_ARR),
    ("<answer>(1e0, 2.0), [3, 4], (5., 6), (7, 8E0), (+9, 10), (11, 1.2e1)</answer>", SIX_ARR),
    ("<answer>(-0.0, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>", np.vstack([[-0.0, 2], SIX_ARR[1:]])),
    ("<answer>\n(1,2)\n(3,4)\n(5,6)\n(7,8)\n(9,10)\n(11,12)\n</answer>", SIX_ARR),  # newlines, no commas
    ("<answer>( 1 , 2 ),(3,4),(5,6),(7,8),(9,10),(11,12)</answer>", SIX_ARR),
    (
        "<answer>(1_0, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # Python float syntax
        np.vstack([[10, 2], SIX_ARR[1:]]),
    ),
    (
        "<answer>(-1.5e-3, -.5), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",
        np.vstack([[-1.5e-3, -0.5], SIX_ARR[1:]]),
    ),
]

INVALID = [
    "no answer here",
    f"<answer>{SIX}",  # truncated -> format-invalid
    f"<answer>{SIX}</answer></answer>",  # two closing tags
    f"<answer><answer>{SIX}</answer>",  # nested opening tags
    f"</answer><answer>{SIX}",  # closing before opening
    "<answer>(1, 2), (3, 4), (5, 6), (7, 8), (9, 10)</answer>",  # 5 pairs
    f"<answer>{SIX}, (13, 14)</answer>",  # 7 pairs
    "<answer>(nan, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",
    "<answer>(inf, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",
    "<answer>(1e999, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # overflow
    "<answer>(1, 2], (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # mixed brackets
    "<answer>(1 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # no comma
    "<answer>(1, 2, 0), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # 3-tuple
    "<answer>((1, 2)), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # nested brackets
    "<answer>(a, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",
    "<answer>(1, ), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",
    "<answer>  </answer>",
    f"<Answer>{SIX}</Answer>",
    "<answer>(1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12</answer>",  # unbalanced
    "<answer>" + ", ".join(["(1e200, 0)"] * 6) + "</answer>",  # finite but absurd
    "<answer>" + ", ".join(["(1e154, 1e154)"] * 6) + "</answer>",  # each square finite, sum overflows
    "<answer>(1000001, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>",  # just beyond the bound
]


# The JSON-style outer list around the pairs (a form real VLMs write often).
LISTED = "[1.0, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]"
OUTER_VALID = [
    f"<answer>[{LISTED}]</answer>",
    f"<answer>[{SIX}]</answer>",  # a list of tuples
    "<answer>\n[\n  [1, 2],\n  [3, 4],\n  [5, 6],\n  [7, 8],\n  [9, 10],\n  [11, 12]\n]\n</answer>",
    f"<answer>waypoints: [{LISTED}] metres</answer>",  # text outside the list
    "<answer>[[1,2],[3,4],[5,6],[7,8],[9,10],[11,12]]</answer>",
]
OUTER_INVALID = [
    "<answer>[[1, 2], [3, 4], [5, 6], [7, 8], [9, 10]]</answer>",  # 5 pairs
    f"<answer>[{LISTED}, [13, 14]]</answer>",  # 7 pairs
    f"<answer>[{LISTED}</answer>",  # unbalanced: no ]
    f"<answer>{LISTED}]</answer>",  # unbalanced: no [
    f"<answer>[{LISTED}]]</answer>",  # one ] too many
    f"<answer>[[{LISTED}]]</answer>",  # two outer lists deep
    f"<answer>({LISTED})</answer>",  # outer tuple: not a list
    "<answer>[[1, 2], [3, 4], [5, 6]], [[7, 8], [9, 10], [11, 12]]</answer>",  # two outer lists
    "<answer>(1, 2), [[3, 4], [5, 6], [7, 8], [9, 10], [11, 12]]</answer>",  # a pair outside the list
    "<answer>[[1, 2], [3, 4], [5, 6], [7, 8], [9, 10]], (11, 12)</answer>",  # a pair after the list
    "<answer>][[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]</answer>",  # brackets reversed
    f"<answer>[{LISTED}, []]</answer>",  # an empty group inside
    "<answer>[[1, 2, 0], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]]</answer>",  # 3-tuple inside
    "<answer>[[[1, 2]], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]]</answer>",  # nested inside
    "<answer>[[1, 2), [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]]</answer>",  # mixed brackets
    "<answer>[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]</answer>",  # flat list
    "<answer>[[1e200, 0], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12]]</answer>",  # beyond the bound
    f"<answer>[{LISTED}]",  # truncated
]


@pytest.mark.parametrize("text", OUTER_VALID)
def test_parse_outer_list_valid(text):
    np.testing.assert_array_equal(parse_waypoints(text), SIX_ARR)
    assert compute_score("x", text, SIX_ARR.tolist()) == {"score": 1.0, "valid": True, "l2": 0.0}


@pytest.mark.parametrize("text", OUTER_INVALID)
def test_parse_outer_list_invalid(text):
    assert parse_waypoints(text) is None
    assert compute_score("x", text, SIX_ARR.tolist())["score"] == 0.0


def test_parse_outer_list_other_dimension():
    text = "<answer>[[1, 2, 3], [4, 5, 6]]</answer>"
    np.testing.assert_array_equal(parse_waypoints(text, num_points=2, dim=3), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("text, expected", VALID)
def test_parse_valid(text, expected):
    got = parse_waypoints(text)
    assert got is not None and got.shape == (6, 2)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("text", INVALID)
def test_parse_invalid(text):
    assert parse_waypoints(text) is None
    assert compute_score("synthetic", text, SIX_ARR.tolist())["score"] == 0.0


def test_coordinate_bound_is_inclusive():
    edge = (
        f"<answer>({-MAX_ABS_COORDINATE:g}, {MAX_ABS_COORDINATE:g}), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>"
    )
    assert MAX_ABS_COORDINATE == 1e6
    np.testing.assert_array_equal(parse_waypoints(edge)[0], [-1e6, 1e6])
    out = compute_score("x", edge, SIX_ARR.tolist())
    assert out["valid"] and 0.0 < out["score"] < 1e-11 and math.isfinite(out["l2"])


@pytest.mark.parametrize("value", ["1e200", "1e154"])
def test_absurd_answer_is_invalid_without_overflow(value):
    text = "<answer>" + ", ".join([f"({value}, {value})"] * 6) + "</answer>"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow RuntimeWarning on the way
        out = compute_score("x", text, SIX_ARR.tolist())
    assert out["score"] == 0.0 and out["valid"] is False and math.isnan(out["l2"])


def test_reward_of_an_overflowing_error_is_zero():
    # arrays handed to Eq. 1 directly (not through the parser): finite, but the squared error overflows
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert trajectory_reward(np.full((6, 2), 1e154), np.zeros((6, 2))) == 0.0
        assert trajectory_reward(np.full((6, 2), -1e200), np.zeros((6, 2))) == 0.0


def test_negative_zero_keeps_sign():
    got = parse_waypoints("<answer>(-0.0, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12)</answer>")
    assert math.copysign(1.0, got[0, 0]) == -1.0


def test_parse_other_count_and_dimension():
    text = "<answer>(1, 2, 3), (4, 5, 6)</answer>"
    np.testing.assert_array_equal(parse_waypoints(text, num_points=2, dim=3), [[1, 2, 3], [4, 5, 6]])
    assert parse_waypoints(text, num_points=2, dim=2) is None


def test_format_round_trip_two_decimals():
    pts = np.array([[1.234, -0.006], [2.0, 3.456], [0, 0], [1, 1], [2, 2], [3, -3.999]])
    text = format_answer(pts)
    assert text.startswith("<answer>(1.23, -0.01), (2.00, 3.46)")
    np.testing.assert_allclose(parse_waypoints(text), np.round(pts, 2), atol=1e-12)
    with pytest.raises(ValueError, match="non-finite"):
        format_waypoints([[np.nan, 0.0]])
    with pytest.raises(ValueError, match="shape"):
        format_waypoints([1.0, 2.0])


# ---- reward (Eq. 1) ------------------------------------------------------------------------


def test_reward_hand_computed():
    gt = np.zeros((6, 2))
    pred = np.zeros((6, 2))
    pred[0] = [3, 4]  # squared distance 25 on one waypoint -> mean 25/6
    assert trajectory_reward(pred, gt) == pytest.approx(1 / (1 + 25 / 6))
    assert trajectory_reward(gt, gt) == 1.0
    assert trajectory_reward(None, gt) == 0.0
    # mean over waypoints, not coordinates: offset (1, 1) everywhere -> msd 2, reward 1/3
    assert trajectory_reward(np.ones((6, 2)), gt) == pytest.approx(1 / 3)


def test_compute_score_fields():
    gt = SIX_ARR + np.array([3.0, 4.0])  # every waypoint 5 m off -> msd 25, Avg L2 5
    out = compute_score("synthetic", f"<answer>{SIX}</answer>", gt.tolist())
    assert out == {"score": pytest.approx(1 / 26), "valid": True, "l2": pytest.approx(5.0)}
    bad = compute_score("synthetic", "garbage", gt.tolist())
    assert bad["score"] == 0.0 and bad["valid"] is False and math.isnan(bad["l2"])
    # ground truth given as a JSON string (verl stores it in the parquet that way)
    assert compute_score("x", f"<answer>{SIX}</answer>", str(SIX_ARR.tolist()))["score"] == 1.0


def test_bad_ground_truth_is_one_clear_error():
    with pytest.raises(ValueError, match="ground_truth"):
        compute_score("x", "<answer>(1, 2)</answer>", [[1.0, float("nan")]])
    with pytest.raises(ValueError, match="ground_truth"):
        compute_score("x", "<answer>(1, 2)</answer>", "not json")


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("<>/answer()[],.-+e0123456789 nafi\n")) | st.characters(), max_size=200))
def test_arbitrary_text_never_raises_and_reward_is_bounded(text):
    span = answer_span(text)
    assert span is None or 0 <= span[0] <= span[1] <= len(text)
    r = compute_score("x", text, SIX_ARR.tolist())["score"]
    assert 0.0 <= r <= 1.0


# ---- answer_token_mask ---------------------------------------------------------------------


def test_answer_token_mask_overlap_rule():
    text = "go <answer>(1, 2)</answer>"
    span = answer_span(text)  # content "(1, 2)" at chars [11, 17)
    assert span == (11, 17)
    offsets = [(0, 3), (3, 11), (11, 13), (13, 17), (17, 26), (26, 26)]
    # "go " | "<answer>" | "(1" | ", 2)" | "</answer>" | zero-width special token
    mask = answer_token_mask(offsets, span)
    assert mask.tolist() == [False, False, True, True, False, False]
    # a token straddling the opening tag and the content overlaps the span -> in
    assert answer_token_mask([(9, 12)], span).tolist() == [True]
    assert answer_token_mask(offsets, None).tolist() == [False] * 6
    assert answer_token_mask(torch.tensor(offsets), span).dtype == torch.bool
    with pytest.raises(ValueError, match="offsets"):
        answer_token_mask([1, 2, 3], span)
