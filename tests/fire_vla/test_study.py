"""The study command (recipe/fire_vla/study.py): each arm's run is the entry's own command with one key
set, every arm's config is checked before anything runs, and the table's numbers by hand."""

from __future__ import annotations

from pathlib import Path

import pytest

from recipe.fire_vla import study as S
from recipe.fire_vla.config import as_config, compose_config


def test_each_arm_is_one_run_of_the_entry_with_its_key(tmp_path):
    root = tmp_path / "run"
    args = S.run_overrides(
        root, "noisy_teacher", 7, ["preset=smoke", "run_dir=elsewhere", "trainer.seed=1", "study.seeds=[7]"]
    )
    cfg = as_config(compose_config(args))
    assert Path(cfg.run_dir) == root / "study" / "noisy_teacher" / "seed7" and cfg.trainer.seed == 7
    assert Path(cfg.init_checkpoint) == root / "sft" / "model" and Path(cfg.data.root) == root / "data"
    assert cfg.algorithm.teacher_context == "student" and cfg.algorithm.route == "unresolved"
    assert as_config(compose_config(S.run_overrides(root, "grpo", 7, []))).algorithm.name == "grpo"
    for arm in S.ARMS:  # every arm a valid config of its own
        from recipe.fire_vla.validation import validate_config

        validate_config(compose_config(S.run_overrides(root, arm, 1, [])))


@pytest.mark.parametrize(
    "key, message",
    [
        ("study.arms=[fire,everything]", "study.arms: expected distinct names"),
        ("study.seeds=[1,1]", "study.seeds: expected distinct"),
    ],
)
def test_bad_study_settings_stop_before_anything_runs(tmp_path, key, message):
    with pytest.raises(SystemExit, match=message):
        S.run_study([f"run_dir={tmp_path}", key])
    assert not (tmp_path / "sft").exists()


def test_summary_by_hand():
    def m(x):
        return {k: x for k in S.METRICS}

    per_run = {"grpo": {1: m(1.0), 2: m(3.0)}, "fire": {1: m(2.0), 2: m(2.0)}}
    out = S.summarize(per_run)
    assert out["arms"]["grpo"]["g_avg_l2"]["mean"] == 2.0
    assert out["arms"]["grpo"]["g_avg_l2"]["std"] == pytest.approx(2**0.5)  # ddof=1 of (1, 3)
    diff = out["minus_baseline"]["fire"]["g_cvar95"]
    assert diff["per_seed"] == {"1": 1.0, "2": -1.0} and diff["pooled"] == 0.0
    assert diff["std"] == pytest.approx(2**0.5)
    text = S.study_markdown(out, [1, 2])
    assert "| fire | pooled | +0.0000 +- 1.4142" in text and "| grpo | standard GRPO" in text
