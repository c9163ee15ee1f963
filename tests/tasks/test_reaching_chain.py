"""The second task end to end on the seconds-sized `preset=smoke`: SFT -> one FIRE-VLA round ->
evaluation -> report, through the same entry points a user runs (`task=reaching`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from engine_utils import run_view

from fire_plugin.router import FrozenDetector
from recipe.fire_vla.__main__ import run_command
from recipe.fire_vla.evaluation import evaluate as E
from recipe.fire_vla.evaluation import report as R
from recipe.fire_vla.tasks.reaching import reaching_score

ROOT = Path(__file__).resolve().parents[2]


def _run(args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=env, check=True, capture_output=True, text=True)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run = tmp_path_factory.mktemp("reaching")
    common = ["task=reaching", "preset=smoke", f"run_dir={run}"]
    # the one command on an empty run dir: round 1 makes its SFT start checkpoint first;
    # every group routed (smoke's 16-token answers are never valid), so the teacher probe has prompts
    routed = ["algorithm.route_quantile=1.0", "algorithm.route_min_valid=0.0"]
    out = _run(["recipe.fire_vla", "+round=1", *common, *routed]).stdout
    assert "running the SFT stage first" in out and (run / "sft" / "done.json").exists()
    for name in ("sft", "fire"):  # FIRE-VLA is the last round of rounds=1 here (one round trained)
        run_command(["stage=eval", f"run_dir={run}", f"eval.name={name}", "eval.split=evaluation", "rounds=1"])
    return run


def test_round_trains_on_reaching_records_with_the_reaching_reward(run):
    records = [json.loads(line) for line in (run / "data" / "records.jsonl").read_text().splitlines()]
    assert all(np.shape(r["future"]) == (8, 3) and set(r["history"][0]) == {"t", "x", "y", "z"} for r in records)
    done = json.loads((run / "fire" / "round1" / "done.json").read_text())
    assert done["reward"] == "reaching_3d" and done["task"] == "reaching" and done["round"] == 1
    assert done["init_weights_sha256"] == done["teacher_weights_sha256"] != done["final_weights_sha256"]
    assert done["updates"] == 2 and all(p.startswith("table-") for row in done["prompt_ids_in_order"] for p in row)


def test_evaluation_scores_with_the_reaching_reward(run):
    settings = json.loads((run / "eval" / "fire" / "evaluation.config.json").read_text())["settings"]
    assert settings["reward"] == "reaching_3d"
    assert settings["prompt_builder"] == "recipe.fire_vla.tasks.reaching.student_context"
    rows = E.read_jsonl(run / "eval" / "fire" / "evaluation.jsonl")
    assert rows and all(np.shape(r["gt"]) == (8, 3) for r in rows)
    for r in rows:
        for c in [r["single"], *r["group"]]:
            expected = reaching_score("eval", c["text"], r["gt"])
            assert c["reward"] == expected["score"] and c["valid"] == expected["valid"]
            assert len(c["l2"]) == 8


def test_report_uses_the_task_horizons_and_scale(run, tmp_path):
    # a smoke model answers nothing valid, so no detector can be calibrated: pass one; the
    # baseline column reuses the SFT records (the chain ran no GRPO job)
    result = R.write_report(
        run_view(run, "eval.n_boot=20", "eval.names=[Common SFT,SFT again,FIRE-VLA]"),
        grpo=run / "eval" / "sft" / "evaluation.jsonl",
        out_dir=tmp_path / "rep",
        detector=FrozenDetector(0.5, 0.05, 0.5),
    )
    md = result["markdown"].read_text()
    assert "| Method | Reward | L2@0.5s | L2@1s | L2@2s | Avg. L2 | Invalid |" in md
    assert "| Any >0.1m rate |" in md and "end-effector waypoint" in md and "reaching_3d" in md
    assert "(x, y, z) points" in md and "the end effector stays put" in md
    tables = json.loads(result["tables"].read_text())["tables"]
    assert [r[0] for r in tables["tab:winsorized"]["rows"]] == ["0.02m", "0.05m", "0.1m", "0.2m", "none"]


def test_report_draws_the_training_curves_from_the_metrics_files(run, tmp_path):
    """Issue 23: the report's training curves are each job's metrics.jsonl, update by update."""
    from recipe.fire_vla.evaluation.curves import KEYS

    result = R.write_report(
        run_view(run, "eval.n_boot=20", "eval.names=[Common SFT,SFT again,FIRE-VLA]"),
        grpo=run / "eval" / "sft" / "evaluation.jsonl",
        out_dir=tmp_path / "rep",
        detector=FrozenDetector(0.5, 0.05, 0.5),
    )
    written = {p.name: p for p in result["figures"]}
    assert {"training_reward.png", "training_psd.png"} <= set(written)
    assert all(written[name].stat().st_size > 0 for name in ("training_reward.png", "training_psd.png"))
    md = result["markdown"].read_text()
    assert "## Training curves" in md and "_Rollout reward mean and valid-answer rate per update" in md
    assert "**tab:teacher_probe**" in md and "| round 1 |" in md  # the mechanism row of the round
    series = json.loads(result["tables"].read_text())["training_curves"]
    assert list(series) == ["FIRE-VLA round 1"]  # the chain ran no GRPO job
    rows = [json.loads(line) for line in (run / "fire" / "round1" / "metrics.jsonl").read_text().splitlines()]
    drawn = series["FIRE-VLA round 1"]
    assert drawn["update"] == [r["update"] + 1 for r in rows]
    for key in KEYS:
        np.testing.assert_array_equal(drawn[key], [r[key] for r in rows])


def test_teacher_probe_answers_a_sample_of_the_rounds_routed_prompts(run):
    """Issue 23, the mechanism in numbers: at the round's end the frozen teacher answers (greedy,
    from its privileged context) a seeded sample of the routed prompts, scored with the task's reward,
    beside the student's group mean reward that routed each of them."""
    rows = [json.loads(line) for line in (run / "fire" / "round1" / "metrics.jsonl").read_text().splitlines()]
    routed = {pid: m for r in rows for pid, m in zip(r["routed_prompt_ids"], r["routed_reward_mean"])}
    assert len(routed) == sum(r["routed_groups"] for r in rows) > 0
    probe = json.loads((run / "fire" / "round1" / "teacher_probe.json").read_text())
    assert json.loads((run / "fire" / "round1" / "done.json").read_text())["teacher_probe"] == probe
    assert probe["routed_prompts"] == len(routed) and probe["prompts"] == min(16, len(routed))
    futures = {
        r["sample_id"]: r["future"] for r in map(json.loads, (run / "data" / "records.jsonl").read_text().splitlines())
    }
    for p in probe["per_prompt"]:
        assert p["student_reward"] == routed[p["sample_id"]]
        assert p["teacher_reward"] == reaching_score("probe", p["teacher_answer"], futures[p["sample_id"]])["score"]
    assert probe["teacher_reward"] == np.mean([p["teacher_reward"] for p in probe["per_prompt"]])


def test_every_model_dir_the_run_wrote_has_its_card(run):
    """A model card (README.md) in every model dir, saying what trained it, from which start, on
    what data, with the job's metrics at its end (engine/models/model_card.py)."""
    dirs = sorted(p.parent for p in run.rglob("model.safetensors"))
    assert dirs == [run / "base_model", run / "fire" / "round1" / "model", run / "sft" / "model"]
    base, fire, sft = ((d / "README.md").read_text() for d in dirs)
    assert "# Tiny random Qwen2.5-VL" in base and "Not trained" in base
    assert "# FIRE-VLA common SFT checkpoint" in sft and f"| start | `{run / 'base_model'}` |" in sft
    assert "task `reaching` (reward `reaching_3d`)" in sft and "split `sft_train`" in sft
    assert "# FIRE-VLA round 1 (`fire/round1`)" in fire
    assert (
        f"| start | `{run / 'sft' / 'model'}` |" in fire and f"| teacher | `{run / 'sft' / 'model'}` (frozen) |" in fire
    )
    assert "| updates | 2 x 2 prompts x G=2 = 8 rollouts; " in fire and "task `reaching`" in fire
    last = json.loads((run / "fire" / "round1" / "metrics.jsonl").read_text().splitlines()[-1])
    assert f"| {last['update']} | {last['reward_mean']:.4g} | {last['valid_fraction']:.4g} |" in fire
    assert json.loads(fire.split("```json\n")[1].split("\n```")[0]) == json.loads(
        (run / "fire" / "round1" / "config.json").read_text()
    )
