"""Benchmark: vectorised scene-clustered paired bootstrap (all 13 rows of tab:clustered) vs. a
plain per-replicate loop, on synthetic data at the paper's scale.

    python bench/bench_clustered.py [--boot 10000] [--loop-boot 200]   (from the repo root)

Data: 6,019 samples in 150 scenes of uneven size, G=4 candidates of 6 waypoints, heavy-tailed
errors (a few candidates tens to hundreds of metres off), ~1% invalid candidates replaced by
the all-zero fallback; three models (reference, baseline, method). The loop recomputes every
statistic with plain numpy on the explicitly repeated rows of each replicate; it runs fewer
replicates and is extrapolated linearly. Not run by the tests.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's fire_plugin

from fire_plugin.bootstrap import scene_draws, scene_index
from fire_plugin.metrics import MethodRecords, method_columns, persistent, tab_clustered

# The paper's frozen detector (Sec. 3.3); router.FrozenDetector holds the same values.
DETECTOR = dict(mean_max=0.4457839238, std_max=0.0747977498, min_valid=0.5)


def synthetic(n_samples=6019, n_scenes=150, group=4, points=6, seed=0):
    rng = np.random.default_rng(seed)
    sizes = rng.multinomial(n_samples - n_scenes, rng.dirichlet(np.full(n_scenes, 2.0))) + 1
    scene_ids = np.repeat([f"scene-{i:04d}" for i in range(n_scenes)], sizes)
    speed = rng.uniform(0.0, 15.0, n_samples)
    t = 0.5 * np.arange(1, points + 1)
    gt = np.stack([speed[:, None] * t, rng.normal(0, 0.05, (n_samples, 1)) * t**2], axis=-1)

    difficulty = rng.random(n_samples)  # shared across models: the same samples are hard

    def model(tail_scale, hard_rate, seed_offset):
        r = np.random.default_rng(seed + seed_offset)
        # per-candidate error scale: lognormal body plus a rare Pareto tail
        scale = 0.25 * r.lognormal(0.0, 0.6, (n_samples, group, 1, 1))
        tail = r.random((n_samples, group, 1, 1)) < 0.01
        scale = np.where(tail, scale + tail_scale * r.pareto(1.5, scale.shape), scale)
        drift = np.cumsum(r.normal(0, 1, (n_samples, group, points, 2)), axis=2) / np.sqrt(points)
        pred = gt[:, None] + scale * drift
        # hard samples: every candidate shares one systematic 1.5-3 m offset -> low reward with
        # low spread, i.e. what the frozen persistent detector flags
        hard = (difficulty < hard_rate + 0.03) & (r.random(n_samples) < hard_rate / (hard_rate + 0.03))
        offset = r.uniform(1.5, 3.0, (n_samples, 1, 1, 1)) * np.array([1.0, 0.3])
        pred = np.where(hard[:, None, None, None], pred + offset, pred)
        valid = r.random((n_samples, group)) > 0.01
        pred = np.where(valid[..., None, None], pred, 0.0)
        msd = (np.linalg.norm(pred - gt[:, None], axis=-1) ** 2).mean(axis=-1)
        reward = np.where(valid, 1.0 / (1.0 + msd), 0.0)
        single = gt[:, None] + 0.2 * r.lognormal(0, 0.5, (n_samples, 1, 1, 1)) * drift[:, :1]
        return MethodRecords(pred_single=single, pred=pred, reward=reward, valid=valid)

    return scene_ids, gt, model(2.0, 0.08, 1), model(6.0, 0.13, 2), model(4.0, 0.11, 3)


def loop_bootstrap(cols_m, cols_b, scene_ids, n_boot, seed):
    """The plain reference: per replicate, build the rows and recompute every statistic."""
    scenes, inverse = scene_index(scene_ids)
    members = [np.flatnonzero(inverse == c) for c in range(scenes.size)]
    draws = scene_draws(scenes.size, n_boot, seed)

    def stats(cols, rows):
        cand = cols["cand_avg_l2"][rows].ravel()
        q95, q99 = np.quantile(cand, 0.95), np.quantile(cand, 0.99)
        ref = cols["reference"][rows]
        return [
            cols["single_avg_l2"][rows].mean(),
            cols["avg_l2"][rows].mean(),
            cols["reward"][rows].mean(),
            np.quantile(cand, 0.90),
            q95,
            q99,
            cand[cand >= q95].mean(),
            cand[cand >= q99].mean(),
            cols["worst"][rows].mean(),
            cols["within_std"][rows].mean(),
            cols["any_above"][rows].mean(),
            cols["persistent"][rows].mean(),
            cols["recovered"][rows].sum() / ref.sum() if ref.any() else np.nan,
        ]

    deltas = np.empty((n_boot, 13))
    for b in range(n_boot):
        rows = np.concatenate([members[c] for c in draws[b]])
        deltas[b] = np.subtract(stats(cols_m, rows), stats(cols_b, rows))
    return deltas


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boot", type=int, default=10000)
    parser.add_argument("--loop-boot", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    scene_ids, gt, reference, baseline, method = synthetic()
    ref_persistent = persistent(reference.reward, reference.valid, **DETECTOR)
    print(
        f"data: {len(scene_ids)} samples, {np.unique(scene_ids).size} scenes, "
        f"G={method.pred.shape[1]}, {ref_persistent.sum()} reference-persistent"
    )

    start = time.perf_counter()
    table = tab_clustered(
        method,
        baseline,
        gt,
        scene_ids,
        ref_persistent,
        n_boot=args.boot,
        seed=args.seed,
        names=("method", "baseline"),
        threshold=10.0,
        **DETECTOR,
    )
    t_vec = time.perf_counter() - start

    kw = dict(DETECTOR, threshold=10.0)
    cols_m = method_columns(method, gt, ref_persistent, **kw)
    cols_b = method_columns(baseline, gt, ref_persistent, **kw)
    start = time.perf_counter()
    loop = loop_bootstrap(cols_m, cols_b, scene_ids, args.loop_boot, args.seed)
    t_loop = time.perf_counter() - start

    # Same seed -> the loop's replicates are the first loop-boot replicates of the vectorised run.
    vec_first = np.stack([r.replicates[: args.loop_boot] for r in table.values()], axis=1)
    max_diff = np.nanmax(np.abs(vec_first - loop))

    print(f"{'row':<26}{'delta':>11}{'ci_low':>11}{'ci_high':>11}  interpretation")
    for name, r in table.items():
        print(f"{name:<26}{r.delta:>11.4f}{r.ci_low:>11.4f}{r.ci_high:>11.4f}  {r.interpretation}")
    per_rep_loop = t_loop / args.loop_boot
    extrapolated = per_rep_loop * args.boot
    print(f"\nvectorised: {args.boot} replicates, 13 rows, {t_vec:.2f} s measured")
    print(
        f"plain loop: {args.loop_boot} replicates, 13 rows, {t_loop:.2f} s measured "
        f"-> {extrapolated:.1f} s extrapolated to {args.boot}"
    )
    print(
        f"speed-up at {args.boot} replicates: {extrapolated / t_vec:.1f}x; "
        f"max |vectorised - loop| over the shared {args.loop_boot} replicates: {max_diff:.2e}"
    )


if __name__ == "__main__":
    main()
