"""Whole jobs with ``rollout.backend=vllm``, as a user runs them (``python -m recipe.fire_vla``):
GRPO for 2 updates and FIRE round 1 with PSD tokens, on an SFT model that answers; the
GRPO job's listening sockets (Ray's and vLLM's) stay on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from listening import assert_loopback_or_documented, watch_job

ROOT = Path(__file__).resolve().parents[2]
# smoke's data with answers long enough to finish (targets are ~100 tiny-tokenizer tokens) and an
# SFT long enough that some RL prompts get valid answers (measured: 1 in 4 held-out at T=0.8)
COMMON = [
    "preset=smoke",
    "rollout.max_response_tokens=128",
    "sft.epochs=80",
    "sft.max_steps=0",
    "sft.lr=5e-3",
    "sft.eval_samples=4",
]
RL = ["rollout.backend=vllm", "trainer.updates=2", "trainer.prompts_per_update=4", "algorithm.group_size=4"]


def env():
    return {k: v for k, v in os.environ.items() if not k.startswith("RAY_")} | {"PYTHONPATH": str(ROOT)}


def job(run_dir, *overrides):
    return [sys.executable, "-m", "recipe.fire_vla", f"run_dir={run_dir}", *COMMON, *overrides]


def metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("vllm_run")
    subprocess.run(job(run, "stage=sft"), cwd=ROOT, env=env(), check=True, capture_output=True, text=True)
    return run


def test_grpo_runs_on_vllm_and_listens_on_loopback_only(run_dir):
    returncode, log, seen = watch_job(job(run_dir, "algorithm=grpo", *RL), env())
    assert returncode == 0, log[-4000:]
    assert "vllm" in log.lower()  # the engine did start in the actor
    assert "Traceback" not in log  # and shut down cleanly with the job
    lines = metrics(run_dir / "grpo")
    assert [line["update"] for line in lines] == [0, 1]
    assert all(line["tokens_per_s"] > 0 for line in lines)
    done = json.loads((run_dir / "grpo" / "done.json").read_text())
    assert done["updates"] == 2 and done["final_weights_sha256"] != done["init_weights_sha256"]
    assert_loopback_or_documented(seen)


def test_fire_round_one_on_vllm_distils_on_routed_answers(run_dir):
    # one round holds all 8 RL prompts; every group routes, so valid answers give PSD tokens
    proc = subprocess.run(
        job(run_dir, "+round=1", "rounds=1", *RL, "algorithm.route_quantile=1.0", "algorithm.route_min_valid=0.0"),
        cwd=ROOT,
        env=env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    lines = metrics(run_dir / "fire" / "round1")
    assert [line["update"] for line in lines] == [0, 1]
    assert sum(line["psd_tokens"] for line in lines) > 0, lines
    assert sum(line["valid_fraction"] for line in lines) > 0
