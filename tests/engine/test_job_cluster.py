"""An RL job's Ray cluster, started before the engine is imported (engine/workers/cluster.py).

The real thing: a private cluster started the way the entry starts it, its roles placed the way
``WorkerGroup`` places them, and each placed actor asked which process it runs in and what that
process had imported before the actor's own code ran.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from recipe.fire_vla.config import as_config, compose_config
from recipe.fire_vla.engine.workers import cluster

ROOT = Path(__file__).resolve().parents[2]

# A FIRE-VLA round's cluster (one actor rank + the teacher): each role's actor reports when its
# process started, against when it was asked for, and whether the engine was imported before it.
PLACED = textwrap.dedent("""
    import json, os, sys, time
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.engine.workers.cluster import job_cluster, place_roles

    cfg = as_config(compose_config(["+round=1", "trainer.device=cpu", "run_dir=" + sys.argv[1]]))
    with job_cluster(cfg):
        import ray

        @ray.remote
        class Probe:
            def __init__(self):
                self.preloaded = "recipe.fire_vla.engine.workers.actor" in sys.modules

            def report(self):
                with open("/proc/self/stat") as f:
                    ticks = int(f.read().rsplit(")", 1)[1].split()[19])
                with open("/proc/uptime") as f:
                    boot = time.time() - float(f.read().split()[0])
                return {"pid": os.getpid(), "started": boot + ticks / os.sysconf("SC_CLK_TCK"),
                        "preloaded": self.preloaded}

        time.sleep(1)  # the prestarted workers are up: the job's driver imports this long and more
        group, actors, teacher = place_roles(1, with_teacher=True, gpu=False)
        asked = time.time()
        probes = [Probe.options(**o).remote() for o in actors + [teacher]]
        reports = ray.get([p.report.remote() for p in probes], timeout=120)
    print(json.dumps({"asked": asked, "reports": reports}), flush=True)
""")


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="process start times come from Linux /proc")
def test_each_role_is_placed_in_a_prestarted_worker_that_imported_the_engine(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    out = subprocess.run(
        [sys.executable, "-c", PLACED, str(tmp_path)],
        cwd=ROOT,
        env={**env, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    reports = result["reports"]
    assert len({r["pid"] for r in reports}) == 2  # the actor rank and the teacher: a process each
    for r in reports:
        assert r["preloaded"], "the engine was not imported before the actor's code ran"
        # a process Ray started for the actor would start after it was asked for (ticks: 10 ms)
        assert r["started"] < result["asked"] - 0.5, "the actor got a fresh process, not a prestarted one"


# The entry's order: Ray (and with it the workers' imports) before the driver imports the engine.
ORDER = textwrap.dedent("""
    import sys
    import recipe.fire_vla.engine.workers.cluster as cluster

    def init_ray(*args, **kwargs):
        print("torch" in sys.modules, "transformers" in sys.modules, flush=True)
        raise SystemExit(0)

    cluster.init_ray = init_ray
    from recipe.fire_vla.__main__ import run_command
    run_command(["algorithm=grpo", "run_dir=" + sys.argv[1]])
""")


def test_the_training_entry_starts_ray_before_it_imports_the_engine(tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", ORDER, str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["False", "False"]  # neither torch nor transformers yet


def _cfg(*overrides):
    return as_config(compose_config(list(overrides)))


def test_sft_trains_without_ray(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("stage=sft started Ray")

    monkeypatch.setattr(cluster, "init_ray", refuse)
    with cluster.job_cluster(_cfg("stage=sft")):
        pass


def test_job_roles_are_the_ranks_and_a_fire_rounds_teacher():
    assert cluster.job_roles(_cfg("algorithm=grpo")) == 1
    assert cluster.job_roles(_cfg("+round=1")) == 2
    assert cluster.job_roles(_cfg("+round=2", "trainer.world_size=2")) == 3


def test_workers_preload_the_engine_only_where_no_gpu_may_be_used(monkeypatch):
    assert cluster.preloads("cpu") == cluster.ENGINE_MODULES
    assert cluster.preloads("cuda") == ()
    monkeypatch.setattr(cluster.glob, "glob", lambda pattern: [])
    assert cluster.preloads("auto") == cluster.ENGINE_MODULES
    monkeypatch.setattr(cluster.glob, "glob", lambda pattern: ["/dev/nvidia0"] if "nvidia" in pattern else [])
    assert cluster.preloads("auto") == ()


@pytest.mark.parametrize(
    ("given", "world_size", "expected"),
    [(None, 1, (4, 4)), (None, 2, (2, 4)), ("1", 1, (1, 1)), ("1", 2, (1, 1)), ("0", 1, (4, 4)), ("x", 2, (2, 4))],
)
def test_the_roles_keep_to_the_threads_the_job_was_given(monkeypatch, given, world_size, expected):
    """The demo gives each of its side-by-side stages OMP_NUM_THREADS; the actors and the teacher
    the job places keep to that share of the cores (each sets torch's threads to it), not all of
    them. A value that is not a positive count is not a share: every core."""
    monkeypatch.setattr(cluster.os, "cpu_count", lambda: 4)
    if given is None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OMP_NUM_THREADS", given)
    assert cluster.role_threads(world_size) == expected
