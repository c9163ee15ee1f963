"""Scene-clustered paired bootstrap (fire_plugin.bootstrap) and tab:clustered (metrics)."""

import numpy as np
import pytest

from fire_plugin import bootstrap as BS
from fire_plugin import metrics as M

# --- the rng convention ---------------------------------------------------------------------


def test_scene_draws_convention_and_first_replicate():
    # scenes sort to a, b, c; one sample each with method - baseline = 1, 10, 100
    scene_ids = np.array(["c", "a", "b"])
    method = {"x": np.array([100.0, 1.0, 10.0])}
    baseline = {"x": np.zeros(3)}
    draws = np.random.default_rng(7).integers(0, 3, (5, 3))
    np.testing.assert_array_equal(BS.scene_draws(3, 5, 7), draws)
    res = BS.clustered_paired_bootstrap(BS.SampleMean("x"), method, baseline, scene_ids, n_boot=5, seed=7)
    per_scene = np.array([1.0, 10.0, 100.0])  # by sorted scene position
    assert res.replicates[0] == pytest.approx(per_scene[draws[0]].mean())
    assert res.delta == pytest.approx(37.0)  # (1 + 10 + 100) / 3 on the full data


def test_draw_counts():
    draws = np.array([[0, 0, 2], [1, 2, 1]])
    np.testing.assert_array_equal(BS.draw_counts(draws, 3), [[2, 0, 1], [0, 2, 1]])


# --- weighted (repeated-scene) quantile and CVaR --------------------------------------------


def _repeat(values, groups, counts_row):
    return np.concatenate([np.tile(values[groups == g], k) for g, k in enumerate(counts_row)])


@pytest.mark.parametrize("seed", range(4))
def test_repeated_quantile_equals_np_quantile_on_repeated_rows(seed):
    rng = np.random.default_rng(seed)
    n_groups = 5
    values = rng.standard_exponential(40) ** 2  # heavy-ish tail, non-dyadic
    values[:6] = values[6]  # ties across groups
    groups = rng.integers(0, n_groups, 40)
    counts = rng.integers(0, 4, (30, n_groups))  # zero counts: a scene left out
    counts[:, groups[0]] += 1
    rv = BS.RepeatedValues(values, groups, n_groups)
    for q in (0.0, 0.1, 0.5, 0.9, 0.95, 0.99, 1.0):
        got_q, got_c = rv.quantile(counts, q), rv.cvar(counts, q)
        for b in range(counts.shape[0]):
            rows = _repeat(values, groups, counts[b])
            want = np.quantile(rows, q)
            assert got_q[b] == want  # bit-identical interpolation
            assert got_c[b] == pytest.approx(rows[rows >= want].mean(), rel=1e-13)


def test_repeated_quantile_hand():
    # group 0: 1, 3; group 1: 10. counts (2, 1) -> 1, 1, 3, 3, 10; median 3; P90 h=3.6 -> 3 + .6*7
    rv = BS.RepeatedValues(np.array([3.0, 10.0, 1.0]), np.array([0, 1, 0]), 2)
    counts = np.array([[2, 1], [1, 0]])
    np.testing.assert_allclose(rv.quantile(counts, 0.5), [3.0, 2.0])
    np.testing.assert_allclose(rv.quantile(counts, 0.9), [7.2, 2.8])
    # CVaR50: mean of values >= 3 -> (3 + 3 + 10) / 3; second replicate: values >= 2 -> 3
    np.testing.assert_allclose(rv.cvar(counts, 0.5), [16 / 3, 3.0])


# --- vectorised bootstrap == a plain loop ---------------------------------------------------


def _small_data(seed=0):
    rng = np.random.default_rng(seed)
    sizes = [1, 4, 2, 5]
    scene_ids = np.repeat(["s3", "s1", "s4", "s2"], sizes)  # unsorted on purpose
    rng.shuffle(scene_ids)
    n = scene_ids.size

    def method():
        # multiples of 1/8: every sum is exact, so vectorised and loop agree bit for bit
        cand = rng.integers(0, 160, (n, 3)) / 8.0
        return {
            "cand": cand,
            "avg": np.floor(cand.mean(axis=1) * 8) / 8,
            "rate": rng.random(n) < 0.4,
            "ref": rng.random(n) < 0.6,
            "rec": rng.random(n) < 0.5,
        }

    return scene_ids, method(), method()


STATS = {
    "mean": BS.SampleMean("avg"),
    "rate": BS.SampleMean("rate"),
    "ratio": BS.SampleRatio("rec", "ref"),
    "p50": BS.CandidateQuantile("cand", 0.5),
    "p90": BS.CandidateQuantile("cand", 0.9),
    "cvar75": BS.CandidateCVaR("cand", 0.75),
    "cvar90": BS.CandidateCVaR("cand", 0.9),
}


def _plain_stat(name, d, rows):
    if name in ("mean", "rate"):
        return np.mean(d["avg" if name == "mean" else "rate"][rows])
    if name == "ratio":
        ref = d["ref"][rows]
        return (d["rec"][rows] & ref).sum() / ref.sum() if ref.any() else np.nan
    cand = d["cand"][rows].ravel()
    q = {"p50": 0.5, "p90": 0.9, "cvar75": 0.75, "cvar90": 0.9}[name]
    thr = np.quantile(cand, q)
    return thr if name.startswith("p") else cand[cand >= thr].mean()


def test_vectorised_bootstrap_equals_plain_loop():
    scene_ids, dm, db = _small_data()
    # the ratio's numerator must be a subset of its denominator for the plain formula
    dm["rec"] &= dm["ref"]
    db["rec"] &= db["ref"]
    n_boot, seed = 300, 11
    res = BS.clustered_paired_bootstrap(STATS, dm, db, scene_ids, n_boot=n_boot, seed=seed)
    scenes = np.unique(scene_ids)
    members = [np.flatnonzero(scene_ids == s) for s in scenes]
    draws = np.random.default_rng(seed).integers(0, scenes.size, (n_boot, scenes.size))
    for name in STATS:
        loop = np.empty(n_boot)
        for b in range(n_boot):
            rows = np.concatenate([members[c] for c in draws[b]])
            loop[b] = _plain_stat(name, dm, rows) - _plain_stat(name, db, rows)
        np.testing.assert_array_equal(res[name].replicates, loop, err_msg=name)
        everything = np.arange(scene_ids.size)
        assert res[name].delta == _plain_stat(name, dm, everything) - _plain_stat(name, db, everything)
        lo, hi = np.nanpercentile(loop, [2.5, 97.5])
        assert (res[name].ci_low, res[name].ci_high) == (lo, hi)
        assert res[name].n_nan == int(np.isnan(loop).sum())


def test_loop_statistic_matches_vectorised_mean():
    scene_ids, dm, db = _small_data(1)
    stats = {"fast": BS.SampleMean("avg"), "slow": BS.LoopStatistic(lambda d: np.mean(d["avg"]))}
    res = BS.clustered_paired_bootstrap(stats, dm, db, scene_ids, n_boot=50, seed=2)
    np.testing.assert_array_equal(res["fast"].replicates, res["slow"].replicates)


def test_ratio_without_denominator_is_nan_and_counted():
    # reference failures only in scene "a" (method recovers it, baseline does not)
    scene_ids = np.array(["a", "b", "b"])
    dm = {"rec": np.array([1.0, 0, 0]), "ref": np.array([1.0, 0, 0])}
    db = {"rec": np.zeros(3), "ref": np.array([1.0, 0, 0])}
    res = BS.clustered_paired_bootstrap(
        BS.SampleRatio("rec", "ref"), dm, db, scene_ids, n_boot=40, seed=0, names=("FIRE", "GRPO")
    )
    draws = np.random.default_rng(0).integers(0, 2, (40, 2))
    without_a = ~(draws == 0).any(axis=1)
    assert res.n_nan == int(without_a.sum()) > 0
    np.testing.assert_array_equal(np.isnan(res.replicates), without_a)
    assert (res.delta, res.ci_low, res.ci_high) == (1.0, 1.0, 1.0)
    assert res.interpretation == "FIRE better"  # recovery: higher is better


# --- interpretation and identical methods ---------------------------------------------------


@pytest.mark.parametrize(
    "low, high, better, want",
    [
        (-2.0, -1.0, "lower", "M better"),
        (-2.0, -1.0, "higher", "B better"),
        (1.0, 2.0, "lower", "B better"),
        (1.0, 2.0, "higher", "M better"),
        (0.0, 1.0, "lower", "Inconclusive"),
        (-1.0, 0.0, "higher", "Inconclusive"),
        (-1.0, 1.0, "lower", "Inconclusive"),
        (np.nan, np.nan, "lower", "Inconclusive"),
    ],
)
def test_interpret(low, high, better, want):
    assert BS.interpret(low, high, better, "M", "B") == want


def test_interpret_rejects_unknown_direction():
    with pytest.raises(ValueError, match="better"):
        BS.interpret(-1.0, -0.5, "smaller", "M", "B")


def _gt(rng, s, t=6):
    return np.cumsum(rng.uniform(0, 2, (s, t, 2)), axis=1)


def _records(rng, gt, g=4, scale=1.0):
    s, t, _ = gt.shape
    pred = gt[:, None] + scale * rng.standard_t(2, (s, g, t, 2))
    valid = rng.random((s, g)) > 0.1
    pred = np.where(valid[..., None, None], pred, 0.0)
    msd = (np.linalg.norm(pred - gt[:, None], axis=-1) ** 2).mean(-1)
    reward = np.where(valid, 1 / (1 + msd), 0.0)
    single = gt[:, None] + 0.3 * rng.standard_normal((s, 1, t, 2))
    return M.MethodRecords(pred_single=single, pred=pred, reward=reward, valid=valid)


ROWS = [
    "Single-sample Avg. L2",
    "G=4 Avg. L2",
    "G=4 reward",
    "Candidate P90",
    "Candidate P95",
    "Candidate P99",
    "Candidate CVaR95",
    "Candidate CVaR99",
    "Worst-of-4 mean",
    "Within-sample std",
    "Any >10m rate",
    "Current persistent rate",
    "Reference recovery rate",
]
DET = dict(mean_max=0.3, std_max=0.1, min_valid=0.5)


def test_identical_methods_give_zero_and_inconclusive():
    rng = np.random.default_rng(3)
    gt = _gt(rng, 60)
    rec = _records(rng, gt)
    scene_ids = rng.integers(0, 8, 60)
    ref = M.persistent(rec.reward, rec.valid, **DET) | (rng.random(60) < 0.3)
    table = M.tab_clustered(rec, rec, gt, scene_ids, ref, n_boot=200, threshold=10.0, **DET)
    assert list(table) == ROWS
    for name, r in table.items():
        assert (r.delta, r.ci_low, r.ci_high) == (0.0, 0.0, 0.0), name
        assert r.interpretation == "Inconclusive"


def test_tab_clustered_point_deltas_are_the_dataset_metrics():
    rng = np.random.default_rng(4)
    gt = _gt(rng, 80)
    rec_m, rec_b = _records(rng, gt, scale=0.5), _records(rng, gt, scale=2.0)
    scene_ids = rng.integers(0, 10, 80)
    ref = rng.random(80) < 0.4
    table = M.tab_clustered(
        rec_m,
        rec_b,
        gt,
        scene_ids,
        ref,
        n_boot=300,
        caps=(3.0,),
        names=("FIRE-VLA", "Standard GRPO"),
        threshold=10.0,
        **DET,
    )

    def summary(rec):
        cand = M.candidate_avg_l2(M.waypoint_errors(rec.pred, gt))
        d = M.distribution_summary(cand, 10.0, caps=(3.0,))
        now = M.persistent(rec.reward, rec.valid, **DET)
        single = M.l2_metrics(M.waypoint_errors(rec.pred_single, gt), {})["avg_l2"]
        return {
            "Single-sample Avg. L2": single,
            "G=4 Avg. L2": d["mean"],
            "G=4 reward": M.sample_group_stats(rec.reward, rec.valid)[0].mean(),
            "Candidate P90": d["p90"],
            "Candidate P95": d["p95"],
            "Candidate P99": d["p99"],
            "Candidate CVaR95": d["cvar95"],
            "Candidate CVaR99": d["cvar99"],
            "Worst-of-4 mean": d["worst_of_g"],
            "Within-sample std": d["within_std"],
            "Any >10m rate": d["any_above_rate"],
            "Current persistent rate": now.mean(),
            "Reference recovery rate": M.recovery_rate(ref, now),
            "Winsorized mean @3m": d["winsor@3"],
        }

    sm, sb = summary(rec_m), summary(rec_b)
    assert list(table) == ROWS + ["Winsorized mean @3m"]
    for name, r in table.items():
        assert r.delta == pytest.approx(sm[name] - sb[name], rel=1e-12, abs=1e-12), name
        assert r.ci_low <= r.ci_high
    # the method has a quarter of the error scale: L2 clearly lower
    assert table["G=4 Avg. L2"].interpretation == "FIRE-VLA better"
    assert table["G=4 reward"].better == "higher"


# --- bad input ------------------------------------------------------------------------------


def test_bad_bootstrap_input():
    scene_ids = np.array(["a", "b"])
    d = {"x": np.zeros(2)}
    with pytest.raises(ValueError, match="not a Statistic"):
        BS.clustered_paired_bootstrap({"m": np.mean}, d, d, scene_ids, n_boot=3)
    with pytest.raises(ValueError, match="no column 'y'"):
        BS.clustered_paired_bootstrap(BS.SampleMean("y"), d, d, scene_ids, n_boot=3)
    with pytest.raises(ValueError, match="2 rows"):
        BS.clustered_paired_bootstrap(BS.SampleMean("x"), {"x": np.zeros(3)}, d, scene_ids, n_boot=3)
    with pytest.raises(ValueError, match="n_boot"):
        BS.clustered_paired_bootstrap(BS.SampleMean("x"), d, d, scene_ids, n_boot=0)
    with pytest.raises(ValueError, match="scene_ids"):
        BS.clustered_paired_bootstrap(BS.SampleMean("x"), d, d, [], n_boot=3)
