"""Group statistics (Eq. 3), GRPO advantages (Eq. 2), training route (Eq. 4), frozen detector."""

import json
import math
import os

import numpy as np
import pytest
import torch

from fire_plugin.groups import GroupStats, group_stats, grpo_advantages
from fire_plugin.router import FrozenDetector, route_unresolved


def stats_of(rows):
    """GroupStats from hand-written (mean, std, valid_frac) rows."""
    mean, std, valid = zip(*rows)
    as64 = lambda xs: torch.tensor(xs, dtype=torch.float64)  # noqa: E731
    return GroupStats(as64(mean), as64(std), as64(valid))


# ---------------------------------------------------------------- group_stats, Eq. 3


def test_group_stats_hand_values_with_invalid_zero_rewards():
    # group 0: r = [1, 0, .5, .5]: mean .5; deviations (.5, -.5, 0, 0): var = .5/4 = .125,
    #          std = sqrt(.125) = 0.35355339059327373 (ddof=0; ddof=1 would give 0.408...).
    # group 1: r = [.8, .8, 0, 0] where the two zeros are invalid responses entering as 0:
    #          mean .4, deviations +-.4, var .16, std .4; valid fraction 2/4 = .5.
    rewards = [[1.0, 0.0, 0.5, 0.5], [0.8, 0.8, 0.0, 0.0]]
    valid = [[True, True, True, False], [True, True, False, False]]
    s = group_stats(rewards, valid)
    assert s.mean.dtype == torch.float64
    assert s.mean.tolist() == pytest.approx([0.5, 0.4], abs=1e-15)
    assert s.std.tolist() == pytest.approx([0.35355339059327373, 0.4], abs=1e-15)
    assert s.valid_frac.tolist() == [0.75, 0.5]
    assert len(s) == 2


def test_group_stats_accepts_numpy_and_01_valid():
    s = group_stats(np.array([[0.2, 0.4]]), np.array([[1, 0]]))
    # mean .3, std = |.1| = .1, valid 1/2
    assert s.mean.item() == pytest.approx(0.3)
    assert s.std.item() == pytest.approx(0.1)
    assert s.valid_frac.item() == 0.5


@pytest.mark.parametrize(
    "rewards, valid, message",
    [
        ([0.1, 0.2], [True, True], "rewards: expected shape"),
        ([[0.1, 0.2]], [[True]], "valid: shape"),
        ([[0.1, float("nan")]], [[True, True]], "non-finite"),
        ([[0.1, 0.2]], [[2, 0]], "valid: expected booleans"),
        (np.zeros((0, 4)), np.zeros((0, 4), bool), "N, G >= 1"),
        ([["a", "b"]], [[True, True]], "rewards: cannot be read"),
    ],
)
def test_group_stats_bad_input(rewards, valid, message):
    with pytest.raises(ValueError, match=message):
        group_stats(rewards, valid)


def test_groupstats_rejects_mismatched_fields():
    with pytest.raises(ValueError, match="equal length"):
        GroupStats(torch.zeros(3), torch.zeros(2), torch.zeros(3))


# ---------------------------------------------------------------- grpo_advantages, Eq. 2


def test_advantages_hand_values_eps_outside_sqrt():
    # r = [1, 0, .5, .5]: mean .5, std sqrt(.125) = .35355339059; A = +-.5 / (std + 1e-6):
    # .5 / .35355439059 = 1.41420956238 (eps inside the sqrt would give 1.41420790555).
    adv = grpo_advantages(torch.tensor([[1.0, 0.0, 0.5, 0.5]], dtype=torch.float64))
    expected = [1.4142095623844086, -1.4142095623844086, 0.0, 0.0]
    assert adv[0].tolist() == pytest.approx(expected, abs=1e-12)
    # eps = .1 makes the placement obvious: .5 / (.35355339059 + .1) = 1.10240604606
    adv = grpo_advantages([[1.0, 0.0, 0.5, 0.5]], eps=0.1)
    assert adv[0, 0].item() == pytest.approx(1.1024060460577119, abs=1e-12)


def test_advantages_all_equal_group_is_exactly_zero():
    # .1 + .1 + .1 = .30000000000000004, so the float mean differs from .1 by ~1e-17 and the
    # plain formula would give ~1e-11 instead of 0.
    adv = grpo_advantages(torch.tensor([[0.1, 0.1, 0.1], [0.0, 0.0, 0.0], [0.3, 0.1, 0.2]]))
    assert adv[0].tolist() == [0.0, 0.0, 0.0]
    assert adv[1].tolist() == [0.0, 0.0, 0.0]
    assert adv[2, 0].item() > 1.0  # a varied group is unaffected
    assert adv.dtype == torch.float32  # a float tensor keeps its dtype


def test_advantages_bad_input():
    with pytest.raises(ValueError, match="rewards: expected shape"):
        grpo_advantages(torch.zeros(4))
    with pytest.raises(ValueError, match="eps"):
        grpo_advantages([[0.0, 1.0]], eps=-1.0)


# ---------------------------------------------------------------- route_unresolved, Eq. 4

# Ten groups (mean, std, valid_frac). Sorted means: .05 .10 .20 .30 .40 .50 .60 .70 .80 .90;
# sorted stds: .00 .01 .02 .04 .05 .08 .10 .15 .20 .25.
BATCH = [
    (0.05, 0.02, 1.00),  # g0
    (0.10, 0.01, 0.75),  # g1
    (0.20, 0.00, 0.25),  # g2: low validity
    (0.30, 0.04, 1.00),  # g3
    (0.40, 0.05, 1.00),  # g4
    (0.50, 0.20, 1.00),  # g5
    (0.60, 0.08, 0.50),  # g6: validity exactly at 0.5
    (0.70, 0.10, 1.00),  # g7
    (0.80, 0.15, 1.00),  # g8
    (0.90, 0.25, 1.00),  # g9
]


def test_route_hand_computed_percentiles_over_all_groups():
    # Linear 30th percentile of 10 values: position h = .3 * (10 - 1) = 2.7 (0-based), so
    # Q = x[2] + .7 (x[3] - x[2]):
    #   Q(mean) = .20 + .7 * (.30 - .20) = .27,   Q(std) = .02 + .7 * (.04 - .02) = .034.
    # mean <= .27: g0 g1 g2; std <= .034: g0 g1 g2; validity >= .5 removes g2.
    routed = route_unresolved(stats_of(BATCH))
    assert routed.dtype == torch.bool
    assert routed.tolist() == [True, True] + [False] * 8


def test_low_validity_group_shifts_route_percentiles_but_is_not_routed():
    # Without g2 the 9 remaining groups give h = .3 * 8 = 2.4:
    #   Q(mean) = .30 + .4 * (.40 - .30) = .34,   Q(std) = .04 + .4 * (.05 - .04) = .044,
    # and g3 (.30, .04) gets routed. With g2 present (never routed itself) g3 is not.
    without_g2 = [row for i, row in enumerate(BATCH) if i != 2]
    assert route_unresolved(stats_of(without_g2)).tolist() == [True, True, True] + [False] * 6
    assert route_unresolved(stats_of(BATCH))[3].item() is False


def test_calibrate_uses_only_valid_groups_and_differs_from_route():
    # Calibration drops g2 (validity .25 < .5): the same numbers as above, .34 and .044.
    detector = FrozenDetector.calibrate(stats_of(BATCH))
    assert detector.mean_max == pytest.approx(0.34, abs=1e-15)
    assert detector.std_max == pytest.approx(0.044, abs=1e-15)
    assert detector.min_valid == 0.5
    # On the same batch it marks g3 too, which the all-groups route (Q = .27, .034) does not.
    assert detector(stats_of(BATCH)).tolist() == [True, True, False, True] + [False] * 6
    assert route_unresolved(stats_of(BATCH)).tolist() != detector(stats_of(BATCH)).tolist()


def test_route_ties_at_threshold_are_routed():
    # Means .1 .2 .2 .2 .9: h = .3 * 4 = 1.2, Q = .2 + .2 * (.2 - .2) = .2 exactly. All stds 0,
    # so Q(std) = 0. With `<=` the three groups AT the threshold are routed (`<` would keep only g0).
    batch = [(0.1, 0.0, 1.0), (0.2, 0.0, 1.0), (0.2, 0.0, 1.0), (0.2, 0.0, 1.0), (0.9, 0.0, 1.0)]
    assert route_unresolved(stats_of(batch)).tolist() == [True, True, True, True, False]


def test_route_can_select_no_group():
    # Means .1 .2 .3 .4 with stds .4 .3 .2 .1: h = .9, Q(mean) = .1 + .9 * .1 = .19 (only g0),
    # Q(std) = .19 (only g3): the two conditions never hold together.
    crossed = [(0.1, 0.4, 1.0), (0.2, 0.3, 1.0), (0.3, 0.2, 1.0), (0.4, 0.1, 1.0)]
    assert not route_unresolved(stats_of(crossed)).any()
    # All groups below the validity floor: nothing routed either.
    invalid = [(0.0, 0.0, 0.25)] * 4
    assert route_unresolved(stats_of(invalid)).tolist() == [False] * 4


def test_route_end_to_end_from_rewards():
    rewards = [[0.1, 0.1, 0.1, 0.1], [0.9, 0.1, 0.5, 0.5], [0.8, 0.8, 0.8, 0.8]]
    valid = [[True] * 4] * 3
    # means .1 .5 .8, stds 0, .2828, 0; h = .6: Q(mean) = .1 + .6 * .4 = .34, Q(std) = 0.
    assert route_unresolved(group_stats(rewards, valid)).tolist() == [True, False, False]


def test_route_bad_input():
    with pytest.raises(ValueError, match="expected GroupStats"):
        route_unresolved(torch.zeros(3))
    with pytest.raises(ValueError, match="quantile"):
        route_unresolved(stats_of(BATCH), quantile=30)
    with pytest.raises(ValueError, match="no groups"):
        route_unresolved(GroupStats(torch.zeros(0), torch.zeros(0), torch.zeros(0)))


# ---------------------------------------------------------------- FrozenDetector


def test_calibrate_without_valid_groups_is_an_error():
    with pytest.raises(ValueError, match="no group has valid_frac >= 0.5"):
        FrozenDetector.calibrate(stats_of([(0.1, 0.0, 0.25), (0.2, 0.1, 0.0)]))


def test_paper_thresholds_from_json_classify_hand_made_groups(tmp_path):
    path = tmp_path / "paper.json"
    path.write_text('{"mean_max": 0.4457839238, "std_max": 0.0747977498, "min_valid": 0.5}')
    detector = FrozenDetector.load(path)
    assert detector == FrozenDetector.paper()
    assert (detector.mean_max, detector.std_max, detector.min_valid) == (0.4457839238, 0.0747977498, 0.5)
    groups = [
        (0.4457839238, 0.0747977498, 0.5),  # exactly at all three thresholds -> marked
        (0.4457839237, 0.0747977497, 1.0),  # just below                        -> marked
        (0.4457839239, 0.0, 1.0),  # mean 1e-10 above                  -> not
        (0.0, 0.0747977499, 1.0),  # std 1e-10 above                   -> not
        (0.0, 0.0, 0.4999999999),  # validity just below 0.5           -> not
    ]
    assert detector(stats_of(groups)).tolist() == [True, True, False, False, False]
    # From rewards: [.4, .4, .45, .45] -> mean .425, std .025: marked. [.2, .2, 0, 0] with the
    # zeros invalid -> mean .1 but std .1 > .0748 (the zeros widen it): not marked.
    s = group_stats([[0.4, 0.4, 0.45, 0.45], [0.2, 0.2, 0.0, 0.0]], [[True] * 4, [True, True, False, False]])
    assert detector(s).tolist() == [True, False]


def test_save_load_round_trip_keeps_at_least_10_significant_digits(tmp_path):
    detector = FrozenDetector(1 / 3, 0.1 + 0.2, 0.5)
    path = tmp_path / "detector.json"
    path.write_text("old content")  # save replaces an existing file
    detector.save(path)
    loaded = FrozenDetector.load(path)
    assert loaded == detector  # exact float equality
    text = json.loads(path.read_text())
    assert text["mean_max"] == 1 / 3
    # significant digits in the written number, e.g. "0.3333333333333333" -> 16
    digits = json.dumps(text["mean_max"]).lstrip("0.")
    assert len(digits) >= 10
    assert os.listdir(tmp_path) == ["detector.json"]  # no temporary file left behind
    assert f"{loaded.std_max:.10g}" == f"{0.1 + 0.2:.10g}"


def test_load_and_construct_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        FrozenDetector.load(bad)
    bad.write_text('{"mean_max": 0.4}')
    with pytest.raises(ValueError, match="lacks std_max, min_valid"):
        FrozenDetector.load(bad)
    with pytest.raises(ValueError, match="mean_max: expected a finite number"):
        FrozenDetector(math.nan, 0.1)
    with pytest.raises(ValueError, match="min_valid"):
        FrozenDetector(0.4, 0.1, 1.5)
