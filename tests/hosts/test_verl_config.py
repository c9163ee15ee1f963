"""The example verl config and FIRE-VLA's start-up checks against verl 0.9.1's own config checks
(docs/verl.md, Config and GPUs): settings, attention, GPU count, the GPU check's overrides."""

from pathlib import Path

import pytest

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")

from fire_plugin.integrations import verl as fv  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def test_example_config_composes_and_passes_the_fire_checks():
    from hydra import compose, initialize_config_dir
    from verl.utils.config import omega_conf_to_dataclass

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_fire_config

    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose(
            "fire_vla",
            overrides=[
                "data.train_files=t.parquet",
                "data.val_files=v.parquet",
                "actor_rollout_ref.model.path=/ckpt/round0",
            ],
        )
    check_fire_config(cfg)
    distillation = omega_conf_to_dataclass(cfg.distillation)
    assert distillation.distillation_loss.loss_settings.use_topk  # the teacher returns its top-k
    assert distillation.teacher_models["default"].model_path == "/ckpt/round0"  # teacher = student init
    assert fv.FireSettings.from_config(cfg.algorithm) == fv.FireSettings()  # paper defaults
    cfg.actor_rollout_ref.actor.ppo_mini_batch_size = 4
    with pytest.raises(ValueError, match="ppo_mini_batch_size"):
        check_fire_config(cfg)


def test_the_start_up_check_covers_the_docs_table():
    """Every row of docs/verl.md's config table is checked at start, all problems in one error."""
    from hydra import compose, initialize_config_dir

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_fire_config

    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose(
            "fire_vla",
            overrides=[
                "data.train_files=t.parquet",
                "data.val_files=v.parquet",
                "actor_rollout_ref.model.path=/ckpt/round0",
                "reward.custom_reward_function.path=pkg://my_missing.rewards",
                "distillation.distillation_loss.topk=0",
                "distillation.teacher_models.teacher_model.model_path=/ckpt/other",
                "distillation.teacher_models.teacher_model.inference.prompt_length=3100",
            ],
        )
    with pytest.raises(ValueError) as error:
        check_fire_config(cfg)
    message = str(error.value)
    for part in (
        "reward.custom_reward_function.path='pkg://my_missing.rewards' (cannot import my_missing.rewards",
        "distillation.distillation_loss.topk=0 (need a positive integer",
        "teacher_model.model_path='/ckpt/other' (need actor_rollout_ref.model.path='/ckpt/round0')",
        "teacher_model.inference.prompt_length=3100 (need >= actor_rollout_ref.rollout.prompt_length + "
        "128 = 3072 + 128",
    ):
        assert part in message, (part, message)
    cfg.reward.custom_reward_function.path = "pkg://recipe.fire_vla.tasks.reaching"  # another task's reward
    cfg.reward.custom_reward_function.name = "reaching_score"
    assert "custom_reward_function" not in _problems(cfg)
    cfg.reward.custom_reward_function.name = "score"
    assert (
        "reward.custom_reward_function.name='score' (no function 'score' in recipe.fire_vla.tasks.reaching)"
        in _problems(cfg)
    )


def _problems(cfg) -> str:
    from recipe.fire_vla.hosts.verl_checks import check_fire_config

    try:
        check_fire_config(cfg)
    except ValueError as error:
        return str(error)
    return ""


def test_a_missing_flash_attn_is_named_at_start():
    from hydra import compose, initialize_config_dir

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_attention

    base = ["data.train_files=t.parquet", "data.val_files=v.parquet", "actor_rollout_ref.model.path=/ckpt/round0"]
    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        shipped = compose("fire_vla", overrides=base)
        packed = compose(
            "fire_vla",
            overrides=[
                *base,
                "actor_rollout_ref.model.use_remove_padding=true",
                "actor_rollout_ref.model.override_config.attn_implementation=flash_attention_2",
            ],
        )
    check_attention(shipped, flash_attn_installed=False)  # sdpa without remove-padding: the tested path
    with pytest.raises(
        ValueError,
        match=r"use_remove_padding=true and attn_implementation=flash_attention_2 "
        r"need flash-attn, which is not installed: pip install 'verl\[fsdp\]==0.9.1'",
    ):
        check_attention(packed, flash_attn_installed=False)
    check_attention(packed, flash_attn_installed=True)


def test_a_dummy_rollout_start_is_refused_where_vllm_normalises_images_in_the_model():
    """verl's default load_format=dummy leaves vLLM's in-model image normalisation random (no sync
    sends it): refused at start where the installed vLLM has it, unless it is turned off."""
    from hydra import compose, initialize_config_dir

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_rollout_weights

    base = ["data.train_files=t.parquet", "data.val_files=v.parquet", "actor_rollout_ref.model.path=/ckpt/round0"]
    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        shipped = compose("fire_vla", overrides=base)
        dummy = compose("fire_vla", overrides=[*base, "actor_rollout_ref.rollout.load_format=dummy"])
        off = compose(
            "fire_vla",
            overrides=[
                *base,
                "actor_rollout_ref.rollout.load_format=dummy",
                "+actor_rollout_ref.rollout.engine_kwargs.vllm.mm_device_do_normalize=false",
            ],
        )
    assert shipped.actor_rollout_ref.rollout.load_format == "auto"
    for normalises in (True, False):
        check_rollout_weights(shipped, normalises_images=normalises)
        check_rollout_weights(off, normalises_images=normalises)
    check_rollout_weights(dummy, normalises_images=False)  # vLLM 0.26: the pixels come normalised
    with pytest.raises(
        ValueError,
        match=r"load_format=dummy: this vLLM normalises images inside the model.*"
        r"load_format=auto .*mm_device_do_normalize=false",
    ):
        check_rollout_weights(dummy, normalises_images=True)


def test_gpu_count_is_checked_before_anything_starts():
    from hydra import compose, initialize_config_dir

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_gpu_count, required_gpus

    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose(
            "fire_vla",
            overrides=[
                "data.train_files=t.parquet",
                "data.val_files=v.parquet",
                "actor_rollout_ref.model.path=/ckpt/round0",
            ],
        )
    assert required_gpus(cfg)[0] == 5  # 4 for actor + rollout, 1 for the teacher
    check_gpu_count(cfg, available=5)
    with pytest.raises(ValueError, match="needs 5 GPUs .* the Ray cluster has 4"):
        check_gpu_count(cfg, available=4)
    # a 4-GPU node (docs/verl.md, GPUs): trainer 2 + teacher 1; verl's own check refuses 3 + 1,
    # since the actor minibatch (8 prompts x 4 samples) does not split over 3 GPUs
    from verl.trainer.ppo.utils import need_critic, need_reference_policy
    from verl.utils.config import validate_config

    cfg.trainer.n_gpus_per_node = 3
    with pytest.raises((AssertionError, ValueError)):
        validate_config(cfg, use_reference_policy=need_reference_policy(cfg), use_critic=need_critic(cfg))
    cfg.trainer.n_gpus_per_node = 2
    validate_config(cfg, use_reference_policy=need_reference_policy(cfg), use_critic=need_critic(cfg))
    check_gpu_count(cfg, available=3)


def test_gpu_check_overrides_fit_verls_schema():
    """bench/gpu_check_verl.sh's command composes and passes verl's own checks (main_ppo's
    validate_config and the dataclass conversions its workers do) and FIRE's, with 2 GPUs."""
    from hydra import compose, initialize_config_dir
    from verl.trainer.ppo.utils import need_critic, need_reference_policy
    from verl.utils.config import omega_conf_to_dataclass, validate_config

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts.verl_checks import check_fire_config, check_gpu_count

    lines = (ROOT / "bench/gpu_check_verl.overrides").read_text().splitlines()
    overrides = [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose(
            "fire_vla",
            overrides=[
                "data.train_files=t.parquet",
                "data.val_files=v.parquet",
                "actor_rollout_ref.model.path=/prep/model",
                *overrides,
            ],
        )
    validate_config(cfg, use_reference_policy=need_reference_policy(cfg), use_critic=need_critic(cfg))
    check_fire_config(cfg)
    check_gpu_count(cfg, available=2)
    omega_conf_to_dataclass(cfg.actor_rollout_ref.actor)
    omega_conf_to_dataclass(cfg.actor_rollout_ref.rollout)
    distillation = omega_conf_to_dataclass(cfg.distillation)
    assert distillation.teacher_models["default"].model_path == "/prep/model"
    assert cfg.trainer.total_training_steps == 2 and "file" in cfg.trainer.logger


# ---- reward (Eq. 1) ------------------------------------------------------------------------


def test_the_manager_class_the_checks_require_is_the_hosts_agent_loop_manager():
    """verl_checks names the manager class as a string (it imports no verl host code); that string
    must be the class verl will load."""
    import importlib

    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.hosts import verl as host
    from recipe.fire_vla.hosts.verl_checks import MANAGER_CLASS

    module, name = MANAGER_CLASS.rsplit(".", 1)
    assert getattr(importlib.import_module(module), name) is host.FireAgentLoopManager
