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
    with pytest.raises(ValueError, match="exceeds rounds=2"):
        round_index(compose_config(["+round=3"]))
    with pytest.raises(ValueError, match="positive integer"):
        round_index(compose_config(["+round=first"]))


@pytest.mark.parametrize("override, key", [("optim.lr=fast", "optim.lr"), ("optim.lrr=1", "optim.lrr"),
                                           ("trainer.world_size=2.5", "trainer.world_size")])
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
    from recipe.fire_vla.config import as_config, load_run_config, save_config

    cfg = as_config(compose_config(["+round=2", "optim.lr=1e-6", "task=reaching"]))
    save_config(cfg, tmp_path / "fire" / "round1")
    again = load_run_config(tmp_path)
    assert again == cfg and again.round == 2 and again.optim.lr == 1e-6 and again.task.dim == 3
    assert load_run_config(tmp_path / "empty").rollout.eval_group_temperature == 0.8   # schema defaults


def test_a_real_model_without_a_path_is_one_clear_error(tmp_path):
    # an empty model.path (`model=qwen2_5_vl_3b model.path=`) used to fail formatting its message:
    # TypeError: 'ModelConfig' object is not subscriptable
    from recipe.fire_vla.config import as_config
    from recipe.fire_vla.pipeline import RunLayout, prepare_base_model

    cfg = as_config(compose_config(["model=qwen2_5_vl_3b", "model.path="]))
    with pytest.raises(ValueError, match=r"model.path: required for model.name=qwen2_5_vl_3b \(a local HF directory\)"):
        prepare_base_model(cfg, RunLayout(str(tmp_path)), {})
