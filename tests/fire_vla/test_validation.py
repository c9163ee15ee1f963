"""Config values are range-checked at the entry, before any data, model or Ray work."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recipe.fire_vla.config import compose_config
from recipe.fire_vla.validation import CHOICES, RANGES, validate_config

ROOT = Path(__file__).resolve().parents[2]

# The values a user reported (issue: bad input at the door), each with the message it must give.
REPORTED = [
    ("trainer.updates=-1", r"trainer.updates: expected an integer in \[0, inf\), got -1"),
    ("rollout.temperature=0", r"rollout.temperature: expected a number in \(0.0, inf\), got 0.0"),
    ("algorithm.group_size=1", r"algorithm.group_size: expected an integer in \[2, inf\), got 1"),
    ("+round=0", r"round: expected an integer in \[1, rounds=2\]"),
    ("+round=3", r"round: expected an integer in \[1, rounds=2\] \(`\+round=1`\), got 3"),
    ("algorithm.clip_ratio=1.0", r"algorithm.clip_ratio: expected a number in \(0.0, 1.0\), got 1.0"),
    ("algorithm.kl_coef=0.1", r"algorithm.kl_coef: 0.1 needs a frozen reference policy's log-probs"),
    ("trainer.prompts_per_update=0", r"trainer.prompts_per_update: expected an integer in \[1, inf\), got 0"),
    ("algorithm.route_quantile=1.5", r"algorithm.route_quantile: expected a number in \[0.0, 1.0\], got 1.5"),
    ("algorithm.psd_lambda=-1", r"algorithm.psd_lambda: expected a number in \[0.0, inf\), got -1.0"),
    ("rollout.max_response_tokens=0", r"rollout.max_response_tokens: expected an integer in \[1, inf\), got 0"),
    ("trainer.micro_batch_size=0", r"trainer.micro_batch_size: expected an integer in \[1, inf\), got 0"),
    ("optim.lr=-1", r"optim.lr: expected a number in \(0.0, 1.0\], got -1.0"),
    ("optim.lr=1e30", r"optim.lr: expected a number in \(0.0, 1.0\], got 1e\+30"),
    ("sft.lr=1e30", r"sft.lr: expected a number in \(0.0, 1.0\], got 1e\+30"),
    ("trainer.keep_checkpoints=0", r"trainer.keep_checkpoints: expected an integer in \[1, inf\), got 0"),
    ("algorithm.jsd_beta=1", r"algorithm.jsd_beta: expected a number in \(0.0, 1.0\), got 1.0"),
    ("algorithm.top_k=0", r"algorithm.top_k: expected an integer in \[1, inf\), got 0"),
    ("optim.betas=[0.9,1.0]", r"optim.betas\[1\]: expected a number in \[0.0, 1.0\), got 1.0"),
    ("model.min_pixels=4000", r"model.min_pixels: 4000 exceeds model.max_pixels=3136"),
    ("data.image_size=50", r"data.image_size: expected a multiple of 28"),
    ("optim.schedule=linear", r"optim.schedule: expected one of constant, cosine, got 'linear'"),
    (
        "trainer.logger=[console,swanlab]",
        r"trainer.logger\[1\]: expected one of console, tensorboard, wandb, mlflow, got 'swanlab'",
    ),
    (
        "trainer.logger=[tensorboard,console,tensorboard]",
        r"trainer.logger: tensorboard is named twice in \['tensorboard', 'console', 'tensorboard'\]",
    ),
]


@pytest.mark.parametrize("override, message", REPORTED, ids=[o for o, _ in REPORTED])
def test_reported_bad_values_are_one_clear_error(override, message):
    with pytest.raises(ValueError, match=message):
        validate_config(compose_config(["preset=smoke", "model.max_pixels=3136", override]))


def _below(low, options):
    """A value just outside ``low`` of the right type."""
    if options.get("integer"):
        return low - 1
    return float(low) if options.get("open_low") else float(low) - 1.0


@pytest.mark.parametrize("key", sorted(RANGES))
def test_every_numeric_knob_refuses_a_value_below_its_range(key):
    low, _, options = RANGES[key]
    cfg = compose_config(["preset=smoke"])
    OmegaConf.update(cfg, key, _below(low, options))
    with pytest.raises(ValueError, match=rf"^{key}: expected an? (integer|number) in "):
        validate_config(cfg)


@pytest.mark.parametrize("key", sorted(CHOICES))
def test_every_choice_knob_refuses_an_unknown_value(key):
    cfg = compose_config(["preset=smoke"])
    OmegaConf.update(cfg, key, "bogus")
    with pytest.raises(ValueError, match=rf"^{key}: expected one of .*, got 'bogus'"):
        validate_config(cfg)


def test_a_tracker_whose_library_is_missing_is_refused_at_start(monkeypatch):
    from recipe.fire_vla.engine.training import tracking

    monkeypatch.setitem(tracking.MODULES, "mlflow", "fire_vla_no_such_module")
    with pytest.raises(
        ValueError,
        match=r"^trainer.logger: mlflow is not installed here \(pip install -e "
        r"'.\[trackers\]'\), or drop it from trainer.logger=\['console', 'mlflow'\]$",
    ):
        validate_config(compose_config(["preset=smoke", "trainer.logger=[console,mlflow]"]))
    validate_config(compose_config(["preset=smoke", "trainer.logger=[]"]))  # metrics.jsonl only


def test_world_size_needs_an_even_split_and_a_core_per_rank_on_cpu():
    with pytest.raises(ValueError, match=r"trainer.world_size: 3 ranks cannot share the 4 responses"):
        validate_config(compose_config(["preset=smoke", "trainer.world_size=3"]))
    with pytest.raises(ValueError, match=r"trainer.world_size: expected at most 2 ranks on this machine's 2 CPUs"):
        validate_config(compose_config(["preset=smoke", "trainer.world_size=4", "trainer.device=cpu"]), cpus=2)
    validate_config(compose_config(["preset=smoke", "trainer.world_size=2", "trainer.device=cpu"]), cpus=2)


@pytest.mark.parametrize(
    "overrides", [[], ["preset=smoke"], ["preset=paper"], ["task=reaching"], ["algorithm=grpo"], ["+round=2"]]
)
def test_the_shipped_presets_are_valid(overrides):
    validate_config(compose_config(overrides), cpus=2)


def test_the_entry_exits_with_one_line_before_any_work(tmp_path):
    run = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "recipe.fire_vla", "preset=smoke", f"run_dir={run}", "trainer.updates=-1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert (
        result.stderr.strip().splitlines()[-1]
        == "config error: trainer.updates: expected an integer in [0, inf), got -1"
    )
    assert "Traceback" not in result.stderr and not (run / "data").exists()


def test_a_bad_dataset_row_is_one_line_and_the_traceback_is_behind_a_flag(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "records.jsonl").write_text('{"sample_id": "s0"\n')
    command = [
        sys.executable,
        "-m",
        "recipe.fire_vla",
        "preset=smoke",
        f"run_dir={tmp_path / 'run'}",
        f"data.root={data}",
        "data.name=nuscenes",
    ]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: RecordError: {data / 'records.jsonl'}: row 1: invalid JSON (Expecting ',' delimiter) "
        "(FIRE_VLA_TRACEBACK=1 shows the traceback)"
    )
    shown = subprocess.run(
        command, cwd=ROOT, capture_output=True, text=True, timeout=120, env={**os.environ, "FIRE_VLA_TRACEBACK": "1"}
    )
    assert shown.returncode == 1 and "Traceback" in shown.stderr and "RecordError" in shown.stderr


def test_an_update_count_the_rounds_cannot_fill_is_refused_before_ray():
    """Issue 46, case 7: smoke's 8 RL prompts over 2 rounds give a round 4 prompts, 2 an update."""
    from recipe.fire_vla.config import compose_config
    from recipe.fire_vla.validation import validate_config

    with pytest.raises(ValueError, match=r"trainer.updates=3 .* exceeds the 4 prompts .*rounds=2"):
        validate_config(compose_config(["preset=smoke", "+round=1", "trainer.updates=3"]))
    validate_config(compose_config(["preset=smoke", "+round=1", "trainer.updates=2"]))
    validate_config(compose_config(["preset=smoke", "algorithm=grpo", "trainer.updates=4"]))  # GRPO: all 8
    with pytest.raises(ValueError, match=r"exceeds the 8 prompts"):
        validate_config(compose_config(["preset=smoke", "algorithm=grpo", "trainer.updates=5"]))
