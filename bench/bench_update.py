"""Time split of FIRE-VLA updates on the tiny model, and the orchestration overhead.

    .venv/bin/python bench/bench_update.py [--updates 6] [--world-size 1] [key=value ...]

Builds (or reuses) a demo-sized run under /tmp/fire_bench (synthetic data, tiny model, a short
SFT so answers are valid and groups get routed), then runs FIRE-VLA round-1 updates with
``route_quantile=1.0`` (every valid group routed, so the teacher path is always timed).
Per update it measures, in the same run: generation, reward, teacher and actor forward/backward
and optimizer time as the workers see them, and the driver's wall time per update. The
orchestration overhead is the wall time not spent inside a stage: Ray calls, pickling,
batch assembly in the driver. Goal (engine issue): overhead <= 10% of an update.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from recipe.fire_vla.config import as_config, compose_config  # noqa: E402
from recipe.fire_vla.engine.training.trainer import Trainer  # noqa: E402
from recipe.fire_vla.layout import RunLayout  # noqa: E402
from recipe.fire_vla.pipeline import rl_job, run_sft_stage  # noqa: E402
from recipe.fire_vla.tasks import make_task  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=6)
    parser.add_argument("--world-size", type=int, default=1)
    parser.add_argument("--run-dir", default="/tmp/fire_bench")
    args, overrides = parser.parse_known_args()
    overrides = [
        f"run_dir={args.run_dir}",
        "sft.epochs=4",
        f"trainer.updates={args.updates}",
        f"trainer.world_size={args.world_size}",
        "trainer.save_every=0",
        "algorithm.route_quantile=1.0",
        *overrides,
    ]
    cfg = as_config(compose_config(overrides))
    layout, task = RunLayout(cfg.run_dir), make_task(cfg.task)
    run_sft_stage(cfg, layout, task)
    job = rl_job(cfg, layout, task)
    shutil.rmtree(job.out_dir, ignore_errors=True)  # always time fresh updates
    Trainer(cfg, job).run()
    rows = [json.loads(line) for line in (job.out_dir / "metrics.jsonl").read_text().splitlines()][1:]
    if not rows:
        raise SystemExit("need --updates >= 2 (the first update includes warm-up and is not timed)")

    def mean(key):
        return statistics.fmean(r.get(key, 0.0) for r in rows)

    total = mean("time_total_s")
    stages = {
        "generation (workers)": mean("worker_generate_s"),
        "reward": mean("time_reward_s"),
        "teacher (worker)": mean("worker_teacher_s"),
        "actor forward/backward": mean("actor_fwd_bwd_s"),
        "optimizer step": mean("actor_optimizer_s"),
    }
    overhead = total - sum(stages.values())
    print(
        f"\n{len(rows)} timed updates (first one skipped), world_size={args.world_size}, "
        f"{cfg.trainer.prompts_per_update} prompts x G={cfg.algorithm.group_size}, "
        f"routed groups/update {mean('routed_groups'):.1f}"
    )
    print(f"{'stage':<26}{'s/update':>10}{'share':>9}")
    for name, seconds in {**stages, "orchestration": overhead}.items():
        print(f"{name:<26}{seconds:>10.3f}{seconds / total:>9.1%}")
    print(f"{'total (driver wall)':<26}{total:>10.3f}{1:>9.0%}")
    print(f"orchestration overhead ratio: {overhead / total:.3f} (goal <= 0.10)")


if __name__ == "__main__":
    main()
