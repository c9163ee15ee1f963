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


def test_study_records_each_arms_settings(tmp_path):
    """Issue 46, case 2: study.json and study.md say what every arm ran with: the settings all runs
    share once, then each arm's own (its ablation key, any setting its seeds differ in)."""
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.saved_config import save_config

    root, seeds = tmp_path / "run", [1, 2]
    for arm in ("grpo", "fire", "no_psd"):
        for seed in seeds:
            extra = ["optim.lr=0.01"] + (["sft.lr=0.5"] if (arm, seed) == ("no_psd", 2) else [])
            cfg = as_config(compose_config(S.run_overrides(root, arm, seed, ["preset=smoke", *extra])))
            layout = RunLayout(cfg.run_dir)
            save_config(cfg, layout.grpo if arm == "grpo" else layout.fire_round(1))
    settings = S.arm_settings(root, ["grpo", "fire", "no_psd"], seeds)
    assert settings["shared"]["optim.lr"] == 0.01 and settings["shared"]["trainer.prompts_per_update"] == 2
    assert not any(k in settings["shared"] for k in S.OWN_KEYS)
    grpo, fire = settings["arms"]["grpo"], settings["arms"]["fire"]
    assert grpo["algorithm.name"] == "grpo" and grpo["algorithm.loss_terms"] == [] and grpo["sft.lr"] == 1e-05
    assert fire["algorithm.name"] == "fire" and fire["algorithm.loss_terms"] == ["psd"]
    assert fire["algorithm.psd_lambda"] == 0.1 and settings["arms"]["no_psd"]["algorithm.psd_lambda"] == 0.0
    assert settings["arms"]["no_psd"]["sft.lr"] == [1e-05, 0.5]  # seed 1, seed 2
    text = S.study_markdown({**S.summarize({}), "settings": settings}, seeds)
    assert "## Settings" in text and "`optim.lr=0.01`" in text and "| no_psd | " in text


def test_frozen_teachers_round_one_is_fires_copied_once_finished(tmp_path):
    """Issue 45, item 4: frozen_teacher's round 1 is the same computation as fire's (the SFT teacher
    either way), so a finished one is copied instead of trained again; an unfinished one is not."""
    import json

    from recipe.fire_vla.engine.checkpoints.weights import dir_weights_hash
    from recipe.fire_vla.layout import RunLayout

    root = tmp_path / "run"
    src = RunLayout(S.run_dir_of(root, "fire", 1)).fire_round(1)
    dst = RunLayout(S.run_dir_of(root, "frozen_teacher", 1)).fire_round(1)
    import torch
    from safetensors.torch import save_file

    (src / "model").mkdir(parents=True)
    save_file({"w": torch.arange(3.0)}, str(src / "model" / "model.safetensors"))
    (src / "model" / "config.json").write_text("{}")
    (src / "checkpoints").mkdir()
    S.reuse_round_one(root, 1)
    assert not dst.exists()  # no done.json: not finished
    (src / "done.json").write_text(json.dumps({"final_weights_sha256": dir_weights_hash(src / "model")}))
    S.reuse_round_one(root, 1)
    assert dir_weights_hash(dst / "model") == dir_weights_hash(src / "model") and not (dst / "checkpoints").exists()
    assert json.loads((dst / "copied_from.json").read_text())["round"] == str(src)
