"""Evaluation statistics (fire_plugin.metrics): hand-computed values for every statistic."""

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.stats
import torch

from fire_plugin import metrics as M

# --- fallback and per-waypoint errors -------------------------------------------------------


def test_apply_fallback_marks_none_and_non_finite_invalid():
    a = np.array([[1.0, 2.0], [3.0, 4.0]])
    bad = np.array([[np.nan, 0.0], [1.0, 1.0]])
    pred, valid = M.apply_fallback([[a, None], [bad, 2 * a]], num_points=2, dim=2)
    assert valid.tolist() == [[True, False], [False, True]]
    assert pred.shape == (2, 2, 2, 2)
    np.testing.assert_array_equal(pred[0, 0], a)
    np.testing.assert_array_equal(pred[0, 1], np.zeros((2, 2)))  # ego stays put
    np.testing.assert_array_equal(pred[1, 0], np.zeros((2, 2)))
    np.testing.assert_array_equal(pred[1, 1], 2 * a)


def test_apply_fallback_marks_absurd_candidates_invalid():
    # finite, but beyond trajectory.MAX_ABS_COORDINATE: the error 1e154 * sqrt(2) per waypoint
    # is finite, its square (and any mean of squares) is not -> invalid, fallback, errors finite
    absurd = [np.full((2, 2), 1e154), np.array([[1e200, 0.0], [0.0, 0.0]]), np.full((2, 2), 1e6 + 1)]
    pred, valid = M.apply_fallback([absurd + [np.full((2, 2), 1e6)]], num_points=2, dim=2)
    assert valid.tolist() == [[False, False, False, True]]
    np.testing.assert_array_equal(pred[0, :3], np.zeros((3, 2, 2)))
    assert np.all(np.isfinite(M.waypoint_errors(pred, np.zeros((1, 2, 2)))))
    with pytest.raises(ValueError, match="fallback must be finite"):
        M.apply_fallback([[None]], fallback=np.full((2, 2), 1e200), num_points=2, dim=2)


def test_apply_fallback_explicit_trajectories():
    shared = np.array([[1.0, 0.0], [2.0, 0.0]])
    pred, _ = M.apply_fallback([[None], [None]], fallback=shared, num_points=2, dim=2)
    np.testing.assert_array_equal(pred[:, 0], [shared, shared])
    per_sample = np.stack([shared, -shared])
    pred, _ = M.apply_fallback([[None], [None]], fallback=per_sample, num_points=2, dim=2)
    np.testing.assert_array_equal(pred[1, 0], -shared)


@pytest.mark.parametrize(
    "candidates, kw, match",
    [
        ([[np.zeros((3, 2))]], {}, "sample 0 candidate 0 has shape"),
        ([[None, None], [None]], {}, "sample 1 has 1 candidates"),
        ([[None]], {"fallback": "last"}, "unknown fallback"),
        ([[None]], {"fallback": np.zeros((5, 2))}, "fallback shape"),
        ([], {}, "no samples"),
    ],
)
def test_apply_fallback_bad_input(candidates, kw, match):
    with pytest.raises(ValueError, match=match):
        M.apply_fallback(candidates, **kw, num_points=6, dim=2)


def test_waypoint_errors_euclidean():
    gt = np.array([[[0.0, 0.0], [1.0, 1.0]]])  # S=1, T=2
    pred = np.array([[[[3.0, 4.0], [1.0, 1.0]], [[0.0, 1.0], [1.0, 3.0]]]])  # G=2
    # |(3,4)| = 5, 0; |(0,1)| = 1, |(0,2)| = 2
    np.testing.assert_allclose(M.waypoint_errors(pred, gt), [[[5.0, 0.0], [1.0, 2.0]]])
    with pytest.raises(ValueError, match="does not match gt"):
        M.waypoint_errors(pred, np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        M.waypoint_errors(np.full_like(pred, np.nan), gt)


# --- L2: AT vs cumulative, within-sample then across ----------------------------------------

# e[S=2, G=2, T=6]
E = np.array([[[1, 2, 3, 4, 5, 6], [0, 0, 0, 0, 0, 6]], [[2, 2, 2, 2, 2, 2], [0, 2, 0, 2, 0, 2]]], dtype=float)


def test_candidate_avg_l2():
    # 21/6 = 3.5, 6/6 = 1; 12/6 = 2, 6/6 = 1
    np.testing.assert_allclose(M.candidate_avg_l2(E), [[3.5, 1.0], [2.0, 1.0]])


#: conf/task/driving.yaml's horizons (the plugin names no task: the caller passes them)
DRIVING_HORIZONS = {"1s": 1, "2s": 3, "3s": 5}


def test_l2_at_waypoint_vs_cumulative():
    per = M.l2_per_sample(E, DRIVING_HORIZONS)
    # avg: sample 0 (3.5 + 1)/2 = 2.25, sample 1 (2 + 1)/2 = 1.5
    np.testing.assert_allclose(per["avg_l2"], [2.25, 1.5])
    # AT 1 s = index 1: sample 0 (2 + 0)/2 = 1, sample 1 (2 + 2)/2 = 2
    np.testing.assert_allclose(per["l2@1s"], [1.0, 2.0])
    # cumulative 1 s = mean of indices 0..1: sample 0 ((1+2)/2 + 0)/2 = 0.75, sample 1 (2 + 1)/2
    np.testing.assert_allclose(per["l2_cum@1s"], [0.75, 1.5])
    out = M.l2_metrics(E, DRIVING_HORIZONS)
    assert out["avg_l2"] == pytest.approx(1.875)
    assert out["l2@1s"] == pytest.approx(1.5) and out["l2_cum@1s"] == pytest.approx(1.125)
    # index 3: s0 (4 + 0)/2 = 2, s1 2 -> 2; cumulative 0..3: s0 (2.5 + 0)/2, s1 (2 + 1)/2 -> 1.375
    assert out["l2@2s"] == pytest.approx(2.0) and out["l2_cum@2s"] == pytest.approx(1.375)
    # index 5: s0 6, s1 2 -> 4; cumulative over all 6 waypoints is the Avg L2
    assert out["l2@3s"] == pytest.approx(4.0) and out["l2_cum@3s"] == pytest.approx(1.875)


def test_l2_custom_horizons_and_range_check():
    out = M.l2_metrics(E, horizons={"0.5s": 0})
    # index 0: s0 (1 + 0)/2 = 0.5, s1 (2 + 0)/2 = 1 -> 0.75; cumulative of one point is the same
    assert out == pytest.approx({"avg_l2": 1.875, "l2@0.5s": 0.75, "l2_cum@0.5s": 0.75})
    with pytest.raises(ValueError, match="outside 0..5"):
        M.l2_metrics(E, horizons={"4s": 7})


# --- candidate distribution -----------------------------------------------------------------

CAND = np.array([[1.0, 2.0], [3.0, 10.0]])  # sorted pool: 1, 2, 3, 10


def test_candidate_percentiles_linear():
    out = M.candidate_percentiles(CAND)
    # linear: h = q * (4 - 1); median h=1.5 -> 2.5; P90 h=2.7 -> 3 + 0.7*7; P95 h=2.85; P99 h=2.97
    assert out == pytest.approx({"median": 2.5, "p90": 7.9, "p95": 8.95, "p99": 9.79})


def test_cvar_definition_includes_ties_at_the_quantile():
    assert M.cvar(CAND, 0.5) == pytest.approx(6.5)  # values >= 2.5: 3, 10
    assert M.cvar(CAND, 0.9) == pytest.approx(10.0)  # values >= 7.9: 10
    assert M.cvar(CAND, 0.0) == pytest.approx(4.0)  # all values: 16 / 4
    assert M.cvar(CAND, 1.0) == pytest.approx(10.0)
    # quantile(0.5) of [1, 2, 2, 2] is 2; the three values equal to it are in the tail
    assert M.cvar([1.0, 2.0, 2.0, 2.0], 0.5) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="alpha"):
        M.cvar(CAND, 95)
    with pytest.raises(ValueError, match="non-empty finite"):
        M.cvar([1.0, np.inf], 0.5)


def test_per_sample_tail_statistics():
    np.testing.assert_allclose(M.worst_of_g(CAND), [2.0, 10.0])
    np.testing.assert_allclose(M.within_sample_std(CAND), [0.5, 3.5])  # |a - b| / 2, ddof=0
    assert M.any_above(CAND, 10.0).tolist() == [False, False]  # 10 is not > 10
    assert M.any_above(CAND, 5.0).tolist() == [False, True]
    np.testing.assert_allclose(M.winsorized(CAND, 3.0), [1.5, 3.0])  # 10 -> 3
    np.testing.assert_allclose(M.winsorized(CAND, 5.0), [1.5, 4.0])  # (3 + 5) / 2


def test_distribution_summary():
    out = M.distribution_summary(CAND, threshold=5.0, caps=(3.0, 5.0))
    assert out == pytest.approx(
        {
            "mean": 4.0,
            "median": 2.5,
            "p90": 7.9,
            "p95": 8.95,
            "p99": 9.79,
            # CVaR95: values >= 8.95 -> 10; CVaR99 likewise
            "cvar95": 10.0,
            "cvar99": 10.0,
            "worst_of_g": 6.0,
            "within_std": 2.0,
            "any_above_rate": 0.5,
            "winsor@3": 2.25,
            "winsor@5": 2.75,
        }
    )


# --- persistent detector and recovery -------------------------------------------------------

DETECTOR = dict(mean_max=0.25, std_max=0.075, min_valid=0.5)


def test_persistent_rule_and_invalid_as_zero():
    rewards = np.array(
        [
            [0.25, 0.25],  # mean 0.25 <= 0.25 (boundary), std 0 -> persistent
            [0.40, 0.10],  # mean 0.25 but std 0.15 > 0.075 -> no
            [0.10, 0.90],  # invalid 0.9 counts as 0: mean 0.05, std 0.05, valid 0.5 -> yes
            [0.10, 0.10],  # both invalid: valid 0 < 0.5 -> no
            [0.30, 0.30],
        ]
    )  # mean 0.3 > 0.25 -> no
    valid = np.array([[1, 1], [1, 1], [1, 0], [0, 0], [1, 1]], dtype=bool)
    mean, std, frac = M.sample_group_stats(rewards, valid)
    np.testing.assert_allclose(mean, [0.25, 0.25, 0.05, 0.0, 0.3])
    np.testing.assert_allclose(std, [0.0, 0.15, 0.05, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(frac, [1.0, 1.0, 0.5, 0.0, 1.0])
    assert M.persistent(rewards, valid, **DETECTOR).tolist() == [True, False, True, False, False]


def test_persistent_accepts_group_stats_objects():
    stats = SimpleNamespace(
        mean=torch.tensor([0.2, 0.2, 0.2]), std=torch.tensor([0.0, 0.1, 0.0]), valid_frac=torch.tensor([1.0, 1.0, 0.25])
    )
    assert M.persistent(stats, **DETECTOR).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="pass valid"):
        M.persistent(np.zeros((2, 2)), **DETECTOR)


def test_recovery_rate():
    ref = np.array([True, True, True, False])
    cur = np.array([True, False, False, True])
    assert M.recovery_rate(ref, cur) == pytest.approx(2 / 3)  # 2 of 3 reference failures negative now
    assert np.isnan(M.recovery_rate(np.zeros(3, bool), np.ones(3, bool)))
    with pytest.raises(ValueError, match="reference"):
        M.recovery_rate(ref, cur[:3])


# --- correlations ---------------------------------------------------------------------------


def test_average_ranks_hand():
    np.testing.assert_allclose(M.average_ranks(np.array([10.0, 20.0, 20.0, 5.0])), [2, 3.5, 3.5, 1])


def test_pearson_hand_and_constant():
    # dx = (-1, 0, 1), dy = (-7/3, -1/3, 8/3): cov 5, ss 2 and 38/3 -> 5 / sqrt(76/3)
    assert M.pearson([1, 2, 3], [2, 4, 7]) == pytest.approx(5 / np.sqrt(76 / 3))
    assert np.isnan(M.pearson([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError, match="same length"):
        M.pearson([1, 2], [1, 2, 3])


def test_spearman_with_ties_matches_scipy():
    x = np.array([1, 2, 2, 3, 5, 5, 5], dtype=float)
    y = np.array([3, 1, 2, 2, 7, 0, 4], dtype=float)
    assert M.spearman(x, y) == pytest.approx(scipy.stats.spearmanr(x, y).statistic, abs=1e-12)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 5, 60).astype(float), rng.integers(0, 3, 60).astype(float)
    assert M.spearman(a, b) == pytest.approx(scipy.stats.spearmanr(a, b).statistic, abs=1e-12)
    assert M.spearman([1, 2, 3, 4], [1, 4, 9, 100]) == pytest.approx(1.0)  # monotone


def test_reward_l2_correlations_rank_vs_linear():
    # sample rewards 1/(1+msd) saturate; a monotone relation gives Spearman 1 but Pearson < 1
    l2 = np.array([[0.1, 0.1], [1.0, 1.0], [10.0, 10.0], [100.0, 100.0]])
    reward = 1.0 / (1.0 + l2**2)
    out = M.reward_l2_correlations(reward, l2)
    assert out["spearman"] == pytest.approx(1.0)
    assert out["pearson"] == pytest.approx(scipy.stats.pearsonr(reward.mean(1), -l2.mean(1)).statistic)
    assert out["pearson"] < 0.8
