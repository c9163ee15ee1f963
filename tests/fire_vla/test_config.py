"""Hydra structured configs: paper defaults, CLI overrides, one clear error for a bad key or type."""

import pytest
from hydra.errors import ConfigCompositionException

from recipe.fire_vla.config import compose_config, round_index


def test_paper_defaults_hold_without_a_preset_override():
    cfg = compose_config(["preset=paper"])
    alg, opt, roll, tr, data = cfg.algorithm, cfg.optim, cfg.rollout, cfg.trainer, cfg.data
    assert (alg.group_size, alg.route_quantile, alg.route_min_valid) == (4, 0.3, 0.5)
    assert (alg.top_k, alg.jsd_beta, alg.jsd_cap, alg.psd_lambda, alg.kl_coef) == (16, 0.5, 0.05, 0.1, 0.0)
    assert (opt.lr, opt.weight_decay, opt.warmup_ratio, opt.grad_clip) == (5e-7, 1e-2, 0.05, 1.0)
    assert (roll.temperature, roll.eval_single_temperature, roll.eval_group_temperature) == (1.0, 0.2, 0.8)
    assert (roll.max_response_tokens, data.max_prompt_tokens, cfg.model.max_pixels) == (384, 3072, 196_608)
    assert (tr.prompts_per_update, data.rl_prompts, data.split_seed, cfg.rounds) == (8, 1200, 42, 2)
    assert (data.calib_samples, data.calib_scenes, data.eval_scenes) == (256, 37, 150)
    # 1,200 prompts / 2 rounds / 8 per update = 75 updates per round (updates=0: one epoch)
    assert tr.updates == 0


def test_cli_overrides_and_round():
    cfg = compose_config(["+round=2", "optim.lr=1e-6", "algorithm=grpo"])
    assert cfg.optim.lr == 1e-6 and cfg.algorithm.name == "grpo" and cfg.algorithm.loss_terms == []
    assert round_index(cfg) == 2
    assert round_index(compose_config([])) == 0
    for bad in ("3", "0", "first"):
        with pytest.raises(ValueError, match=r"^round: expected an integer in \[1, rounds=2\] \(`\+round=1`\)"):
            round_index(compose_config([f"+round={bad}"]))


@pytest.mark.parametrize(
    "override, key",
    [("optim.lr=fast", "optim.lr"), ("optim.lrr=1", "optim.lrr"), ("trainer.world_size=2.5", "trainer.world_size")],
)
def test_bad_key_or_type_is_one_clear_error(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        compose_config([override])
    message = str(err.value) + str(err.value.__cause__ or "")
    assert key.split(".")[-1] in message


def test_recipe_fire_knobs_are_the_plugin_settings_under_the_same_names():
    from dataclasses import asdict

    from fire_plugin.settings import PAPER
    from recipe.fire_vla.config import AlgorithmConfig

    recipe = asdict(AlgorithmConfig())
    assert {name: recipe[name] for name in asdict(PAPER)} == asdict(PAPER)


def test_saved_run_config_reloads_through_the_schema(tmp_path):
    from recipe.fire_vla.config import as_config
    from recipe.fire_vla.saved_config import load_run_config, save_config

    cfg = as_config(compose_config(["+round=2", "optim.lr=1e-6", "task=reaching"]))
    save_config(cfg, tmp_path / "fire" / "round1")
    again = load_run_config(tmp_path)
    assert again == cfg and again.round == 2 and again.optim.lr == 1e-6 and again.task.dim == 3
    assert load_run_config(tmp_path / "empty").rollout.eval_group_temperature == 0.8  # schema defaults


def test_a_real_model_without_a_path_is_one_clear_error(tmp_path):
    # an empty model.path (`model=qwen2_5_vl_3b model.path=`) used to fail formatting its message:
    # TypeError: 'ModelConfig' object is not subscriptable
    from recipe.fire_vla.config import as_config
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import prepare_base_model
    from recipe.fire_vla.tasks import make_task

    cfg = as_config(compose_config(["model=qwen2_5_vl_3b", "model.path="]))
    with pytest.raises(ValueError, match=r"model.path: required for model.name=qwen2_5_vl_3b \(a local HF directory\)"):
        prepare_base_model(cfg, RunLayout(str(tmp_path)), make_task(cfg.task), {})


def test_the_verl_config_takes_the_schema_values_from_the_generated_file():
    """conf/verl/fire_schema.yaml is what ``python -m recipe.fire_vla.hosts.verl_conf`` writes from the
    schema (rerun it after a default changes), fire_vla.yaml composes it and repeats none of its keys,
    and the values are the schema's single sources (``fire_plugin.settings.PAPER``, the recipe schema)."""
    from dataclasses import fields
    from pathlib import Path

    from omegaconf import OmegaConf

    from fire_plugin.settings import PAPER, FireSettings
    from recipe.fire_vla.config import FireVLAConfig
    from recipe.fire_vla.hosts import verl_conf

    assert verl_conf.PATH.read_text() == verl_conf.render(), "run: python -m recipe.fire_vla.hosts.verl_conf"
    generated = OmegaConf.load(verl_conf.PATH)
    for f in fields(FireSettings):
        if f.name != "top_k":  # verl's own key: distillation.distillation_loss.topk
            assert generated.algorithm.fire[f.name] == getattr(PAPER, f.name), f.name
    s = FireVLAConfig()
    assert generated.distillation.distillation_loss.topk == PAPER.top_k
    assert generated.actor_rollout_ref.actor.optim.lr == s.optim.lr and generated.trainer.total_training_steps == 75
    main = OmegaConf.load(Path(__file__).resolve().parents[2] / "conf/verl/fire_vla.yaml")
    assert list(main.defaults) == ["ppo_trainer", "fire_schema", "_self_"]

    def leaves(cfg, prefix=""):
        for key, value in cfg.items():
            yield from leaves(value, f"{prefix}{key}.") if isinstance(value, dict) else [prefix + key]

    mine = set(leaves(OmegaConf.to_container(main)))
    assert not mine & set(leaves(OmegaConf.to_container(generated)))  # one home per value


def test_read_stages_take_the_runs_settings_with_the_commands_keys_on_top(tmp_path):
    """``stage=eval | calibrate | report``: one reader of the run config (``stage_config``)."""
    import json
    import subprocess
    import sys

    from recipe.fire_vla.config import as_config
    from recipe.fire_vla.saved_config import stage_config

    trained = as_config(
        compose_config(
            [
                "task=reaching",
                "preset=smoke",
                "rollout.eval_group_size=3",
                "algorithm.route_quantile=0.4",
                f"run_dir={tmp_path / 'elsewhere'}",
            ]
        )
    )
    from dataclasses import asdict

    (tmp_path / "sft").mkdir()
    (tmp_path / "sft" / "config.json").write_text(json.dumps({**asdict(trained), "stage": "sft"}))
    cfg, given = stage_config(["stage=eval", f"run_dir={tmp_path}", "eval.name=grpo", "rollout.eval_group_size=4"])
    assert (cfg.stage, cfg.eval.name, cfg.run_dir) == ("eval", "grpo", str(tmp_path))  # the command's
    assert cfg.task.name == "reaching" and cfg.task.num_points == 8  # the run's
    assert (
        cfg.algorithm.route_quantile == 0.4 and cfg.rollout.max_response_tokens == trained.rollout.max_response_tokens
    )
    assert cfg.rollout.eval_group_size == 4  # named on the command line, though it is the default
    assert "model.max_pixels" in given  # the run saved its pixel limits
    bare, given = stage_config(["stage=report", f"run_dir={tmp_path / 'none'}"])  # no saved config: defaults
    assert bare.task.name == "driving" and not any(k.startswith("model.") for k in given)
    # a bad value in the read stage's own section: one line, exit 1, before anything is read
    out = subprocess.run(
        [sys.executable, "-m", "recipe.fire_vla", "stage=report", f"run_dir={tmp_path}", "eval.names=[a,a,b]"],
        capture_output=True,
        text=True,
    )
    assert (
        out.returncode == 1
        and out.stderr.strip().splitlines()[-1]
        == "config error: eval.names: expected three distinct labels [reference, baseline, method], got ['a', 'a', 'b']"
    )


def test_a_resume_compares_against_the_saved_config_less_removed_keys():
    """A config.json saved before a knob was removed (trainer.log_every) resumes like today's."""
    from dataclasses import asdict

    from recipe.fire_vla.config import as_config
    from recipe.fire_vla.saved_config import resume_differences

    cfg = as_config({})
    saved = asdict(cfg)
    saved["trainer"]["log_every"] = 10
    assert resume_differences(saved, cfg) == ({}, {})
    saved["optim"]["lr"] = 1e-3
    assert resume_differences(saved, cfg)[0] == {"optim.lr": (1e-3, cfg.optim.lr)}
