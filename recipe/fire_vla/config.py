"""Structured configs: every paper knob is a typed key with the paper's default.

Registered in Hydra's ConfigStore as ``fire_vla_schema``; ``conf/fire_vla.yaml`` extends it,
so an unknown key or a wrong type fails at start-up with one message naming the key. Each numeric
knob's allowed range sits beside its default (:func:`knob`), each closed set of values beside its
field (:func:`choice`); ``validation.py`` checks them all at the entry, before any worker starts.
Defaults follow the paper (Sec. 4.1, App. B); the CPU demo overrides sizes through
``preset=demo`` (the default) and ``preset=paper`` restores the paper's scale. What a job saves
of its config and what later commands read back from it: :mod:`.saved_config`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from fire_plugin.settings import PAPER, ROUTES


def knob(default, low=None, high=None, *, open_low: bool = False, open_high: bool = False):
    """A numeric field with its allowed range: ``[low, high]`` (``None``: unbounded; ``open_*``
    excludes the end). An int default makes it an integer knob; a list default is checked per item."""
    sample = default[0] if isinstance(default, list) else default
    options = {
        "integer": isinstance(sample, int) and not isinstance(sample, bool),
        "open_low": open_low,
        "open_high": open_high,
    }
    bounds = (low, high, {k: v for k, v in options.items() if v})  # check_range's arguments
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"range": bounds, "each": True})
    return field(default=default, metadata={"range": bounds})


def choice(default: str, *others: str):
    """A string field that takes one of a closed set of values, the first being the default."""
    return field(default=default, metadata={"choices": (default, *others)})


def choices(default: list, allowed: tuple):
    """A list field each of whose items is one of ``allowed``."""
    return field(default_factory=lambda: list(default), metadata={"choices": allowed, "each": True})


#: ``trainer.logger``'s trackers, verl's names for them (engine/training/tracking.py).
TRACKERS = ("console", "tensorboard", "wandb", "mlflow")


#: The shipped tiny base that reads its context (``model.tiny_base=reader``), made once by
#: ``stage=pretrain`` (its README says with which command, commit, steps and reading check).
TINY_READER = Path(__file__).resolve().parent / "assets" / "tiny_reader"


@dataclass
class ModelConfig:
    name: str = "tiny"
    # HF directory SFT starts from (the base model). Empty for `tiny`: model.tiny_base. RL jobs
    # start from `init_checkpoint` or the run dir's convention instead.
    path: str = ""
    # `tiny`'s base: `reader`, the shipped pretrained tiny model whose teacher reads <priv>
    # (TINY_READER, made by stage=pretrain; its sizes are fixed), or `random`, built offline under
    # the run dir from the tiny_* sizes below (a from-scratch model: its teacher cannot read,
    # docs/results.md)
    tiny_base: str = choice("reader", "random")
    max_pixels: int = knob(196_608, 1)  # App. B: images contain at most 196,608 pixels
    min_pixels: int = knob(3_136, 1)
    # The random tiny model's sizes and seed (model.tiny_base=random, and stage=pretrain's start).
    tiny_hidden: int = knob(128, 1)
    tiny_layers: int = knob(2, 1)
    tiny_heads: int = knob(4, 1)
    tiny_kv_heads: int = knob(2, 1)
    tiny_vision_depth: int = knob(2, 1)
    tiny_vision_hidden: int = knob(64, 1)
    tiny_vocab_size: int = knob(1024, 1)
    seed: int = knob(0, 0)


@dataclass
class NuScenesConfig:
    """What ``python -m recipe.fire_vla.data.nuscenes`` converts (``data=nuscenes``): the tables'
    version and the scene lists of evaluation and training (names in a JSON file of lists, or
    nuscenes-devkit's official lists when ``scene_lists`` is empty)."""

    version: str = "v1.0-trainval"
    scene_lists: str = ""
    eval_list: str = "val"
    train_list: str = "train"


@dataclass
class DataConfig:
    name: str = "synthetic"
    root: str = ""  # dataset dir (records.jsonl + splits.json); synthetic: generated
    image_root: str = ""  # where record image paths are relative to (default: root)
    num_scenes: int = knob(40, 1)  # synthetic generator size
    samples_per_scene: int = knob(12, 1)
    image_size: int = knob(112, 28)  # square, a multiple of 28 (patch 14 x merge 2)
    rl_prompts: int = knob(1200, 1)  # App. B: 1,200 prompts, seed 42
    calib_samples: int = knob(256, 1)  # Sec. 3.2: 256 samples from 37 scenes
    calib_scenes: int = knob(37, 1)
    eval_scenes: int = knob(150, 1)
    split_seed: int = knob(42, 0)  # seed of the scene-disjoint splits of a generated dataset
    max_prompt_tokens: int = knob(3072, 1)
    nuscenes: NuScenesConfig = field(default_factory=NuScenesConfig)


@dataclass
class TaskConfig:
    """The VLA task (``task=driving`` | ``task=reaching``, conf/task/): what the answer is and how
    it is scored and reported. ``name`` picks the task's code in ``recipe.fire_vla.tasks.TASKS``
    (dataset, prompts); everything downstream of the answer text reads only these settings."""

    name: str = "driving"
    reward: str = "trajectory"  # name in fire_plugin.reward.REWARDS (the reward hook's score function)
    num_points: int = knob(6, 1)  # waypoints per answer
    dim: int = knob(2, 1)  # coordinates per waypoint
    # metric name -> waypoint index: L2@<name> is the error AT that waypoint (driving: {1s: 1, 2s: 3,
    # 3s: 5}). Empty here because Hydra merges dicts key by key: each conf/task/*.yaml sets its own.
    horizons: dict = field(default_factory=dict)
    # "Any > X m" severe-error rate; also scales the qualitative criteria
    severe_threshold: float = knob(10.0, 0.0, open_low=True)
    winsor_caps: list = knob([3.0, 5.0, 10.0, 20.0], 0.0, open_low=True)  # App. E caps (m), each


@dataclass
class AlgorithmConfig:
    name: str = choice("fire", "grpo")
    advantage: str = "fire_grpo"  # name in fire_plugin.hooks.ADVANTAGES
    loss_terms: list = field(default_factory=lambda: ["psd"])
    group_size: int = knob(4, 2)  # G (G=1 has no group baseline: every advantage is 0)
    # FIRE's knobs: names and paper defaults from fire_plugin.settings (the verl host reads the
    # same names under algorithm.fire.<name>).
    adv_eps: float = PAPER.adv_eps
    route: str = choice(*ROUTES)  # which groups get PSD: the paper's gate or a control (settings.ROUTES)
    route_quantile: float = PAPER.route_quantile
    route_min_valid: float = PAPER.route_min_valid
    top_k: int = PAPER.top_k
    jsd_beta: float = PAPER.jsd_beta
    jsd_cap: float = PAPER.jsd_cap
    psd_lambda: float = PAPER.psd_lambda
    clip_ratio: float = knob(0.2, 0.0, 1.0, open_low=True, open_high=True)  # the ratio's clip range (1 +- eps)
    # GRPO's KL penalty: off in the paper (App. B). A value > 0 is refused at the door: the recipe keeps
    # no reference policy to take log-probs from (validation.py says so in its error).
    kl_coef: float = knob(0.0, 0.0)
    # Ablations of what the teacher is (docs/design.md, "Ablations"): its context, the privileged c^T
    # (the paper) or the student's own c^S (same weights, no hidden future: the noisy-teacher
    # control); and teacher promotion, each round's teacher frozen from that round's start weights
    # (the paper: round k's teacher is round k-1's merged model) or kept at the SFT model.
    teacher_context: str = choice("privileged", "student")
    teacher_promotion: bool = True


@dataclass
class OptimConfig:
    lr: float = knob(5e-7, 0.0, 1.0, open_low=True)  # above 1, AdamW moves each weight by more than 1 a step
    weight_decay: float = knob(1e-2, 0.0)
    warmup_ratio: float = knob(0.05, 0.0, 1.0)
    grad_clip: float = knob(1.0, 0.0, open_low=True)
    betas: list = knob([0.9, 0.999], 0.0, 1.0, open_high=True)  # each
    schedule: str = choice("constant", "cosine")  # after linear warm-up


@dataclass
class RolloutConfig:
    backend: str = choice("hf", "vllm")  # vllm: docs/vllm.md; trainer.world_size=1 only
    # vllm: GPU share for its weights + KV cache (the actor keeps the rest)
    gpu_memory_utilization: float = knob(0.4, 0.0, 1.0, open_low=True)
    enforce_eager: bool = False  # vllm: skip CUDA graphs / compilation (faster start, slower decode)
    temperature: float = knob(1.0, 0.0, open_low=True)  # training rollouts; the update divides logits by it
    top_p: float = knob(1.0, 0.0, 1.0, open_low=True)
    max_response_tokens: int = knob(384, 1)
    # Responses per generate call on one rank; 0 = all of the rank's prompts x G in one call (the
    # fastest on CPU and on a GPU with room for them; lower it when the KV cache does not fit, to a
    # multiple of algorithm.group_size so that each group still shares one prompt forward).
    batch_size: int = knob(0, 0)
    eval_single_temperature: float = knob(0.2, 0.0)  # 0 = greedy
    eval_group_temperature: float = knob(0.8, 0.0)
    eval_group_size: int = knob(4, 1)


@dataclass
class TrainerConfig:
    prompts_per_update: int = knob(8, 1)  # global batch: 8 prompt groups
    updates: int = knob(0, 0)  # 0 = one epoch over the round's prompts (75 at paper scale)
    micro_batch_size: int = knob(4, 1)  # responses per forward/backward
    # recompute each block's activations in the backward pass (transformers' gradient checkpointing,
    # non-reentrant) instead of keeping them: same loss and gradients, about a third more update
    # compute, a fraction of the activation memory (engine/models/memory.py; docs/vllm.md, GPU memory)
    gradient_checkpointing: bool = False
    world_size: int = knob(1, 1)  # actor ranks (FSDP2)
    save_every: int = knob(25, 0)  # 0 = only at the end
    keep_checkpoints: int = knob(2, 1)
    resume: str = "auto"  # auto | never | <checkpoint dir>
    seed: int = knob(42, 0)
    device: str = choice("auto", "cpu", "cuda")
    object_store_mb: int = knob(256, 64)
    # Seconds a worker may take to answer one call (start-up with the model load, a rollout, an
    # update, a save) before the job fails naming it: a stopped or hung worker ends the job.
    worker_timeout_s: float = knob(3600.0, 0.0, open_low=True)
    # FIRE rounds: at the end, the frozen teacher answers (greedy, from its privileged context) this
    # many of the round's routed prompts, a seeded sample; its reward beside the student's on them
    # (teacher_probe.json, the report's mechanism table). 0 = no probe.
    teacher_probe_prompts: int = knob(16, 0)
    # Empty: a private single-node Ray cluster on loopback, shut down with the job. "auto" or
    # "HOST:PORT": join that running cluster (its token must be readable here; docs/security.md, "Ray and security").
    ray_address: str = ""
    # Where each step's metrics go besides metrics.jsonl (always written), as verl's trainer.logger:
    # console (the progress bar), tensorboard (<job>/tensorboard), wandb (offline, <job>/wandb, unless
    # WANDB_MODE says otherwise), mlflow (RUN/mlflow.db unless MLFLOW_TRACKING_URI names another store).
    # wandb and mlflow: pip install -e '.[trackers]'. The trackers' project and this run's name in them
    # (empty: the run dir's name).
    logger: list = choices(["console", "tensorboard"], TRACKERS)
    project_name: str = "fire_vla"
    experiment_name: str = ""


@dataclass
class SFTConfig:
    epochs: int = knob(3, 1)
    lr: float = knob(1e-5, 0.0, 1.0, open_low=True)
    batch_size: int = knob(8, 1)
    max_steps: int = knob(0, 0)  # 0 = epochs decide
    eval_samples: int = knob(32, 0)
    # share of each batch whose rows read their sample's teacher context c^T instead of c^S (same
    # target): keeps a reading base reading through SFT (engine/training/sft.py, reading_rows); 0 =
    # student-only SFT
    reading_mix: float = knob(0.0, 0.0, 1.0)


@dataclass
class PretrainConfig:
    """``stage=pretrain`` (engine/training/pretrain.py): the tiny base learns to copy from its context,
    an induction phase then a reading phase, each ending when its held-out check passes (measured:
    docs/results.md, "A base that reads"). The model's size is ``model.tiny_*``."""

    induction_steps: int = knob(4000, 0)  # at most; ends when the second-copy loss <= induction_target
    induction_batch: int = knob(64, 1)
    induction_length: int = knob(64, 4)  # tokens per sequence
    induction_tokens: int = knob(64, 2)  # the random tokens' vocabulary
    induction_lr: float = knob(3e-3, 0.0, 1.0, open_low=True)
    induction_target: float = knob(0.2, 0.0)  # held-out second-copy loss, nats/token
    reading_steps: int = knob(2000, 0)  # at most; ends when the reading check passes
    reading_batch: int = knob(32, 1)
    reading_lr: float = knob(1e-3, 0.0, 1.0, open_low=True)
    reading_target: float = knob(0.1, 0.0)  # the reading check: held-out answer NLL, nats/token
    check_every: int = knob(50, 1)
    check_samples: int = knob(64, 2)
    save_every: int = knob(50, 1)
    corpus_scenes: int = knob(40, 1)  # scenes per task of the tokenizer's and the reading phase's corpus
    seed: int = knob(0, 0)  # the corpus (scenes seed, held-out seed + 1) and every step's data


@dataclass
class EvalConfig:
    """``stage=eval | calibrate | report`` (``recipe.fire_vla.evaluation``). These stages read the
    run's own settings (its ``config.json``: task, data, pixel limits, ``rollout.eval_*``) with the
    command's overrides on top (:func:`stage_config`)."""

    name: str = "sft"  # eval: the method, its model from the run layout (fire: the last round)
    model: str = ""  # eval: an HF dir to evaluate instead of the layout's model for `name`
    split: str = "evaluation"  # eval: the split evaluated; report: the split reported
    limit: int = knob(0, 0)  # eval: the first N samples only (0: all)
    # eval: samples per generate call (x G in the group call; the G copies share one prompt forward).
    # Demo, 96 samples: 8 per call 19.6 s, 32 per call 14.2 s for one checkpoint.
    batch_size: int = knob(32, 1)
    seed: int = knob(0, 0)  # eval: the sampling seed; report: the bootstrap seed
    # report: the labels of the reference, baseline and method (records: RUN/eval/{sft,grpo,fire})
    names: list = field(default_factory=lambda: ["Common SFT", "Standard GRPO", "FIRE-VLA"])
    n_boot: int = knob(10_000, 1)  # report: bootstrap replicates


@dataclass
class StudyConfig:
    """``python -m recipe.fire_vla.study`` (recipe/fire_vla/study.py): these arms x these training seeds,
    from one SFT checkpoint, each run evaluated, one table. Measured here: see docs/results.md, "Study"."""

    seeds: list = knob([1, 2, 3], 0)  # trainer.seed of each run: the prompt order and the rollouts' sampling
    arms: list = field(
        default_factory=lambda: ["grpo", "fire", "noisy_teacher", "random_route", "frozen_teacher", "no_psd"]
    )


@dataclass
class FireVLAConfig:
    run_dir: str = "runs/default"
    stage: str = choice("rl", "sft", "eval", "calibrate", "report", "pretrain")
    task: TaskConfig = field(default_factory=TaskConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    sft: SFTConfig = field(default_factory=SFTConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    study: StudyConfig = field(default_factory=StudyConfig)
    # Self-evolution rounds (Sec. 3.5). A round job is launched with `+round=k`, which adds the
    # key `round` (it is deliberately absent here: Hydra's `+` only appends absent keys, and a
    # config group cannot have numeric option names). Read it with `round_index(cfg)`.
    rounds: int = knob(2, 1)
    # HF directory this RL job starts from (FIRE-VLA's teacher is frozen from it too), e.g. an SFT
    # checkpoint made elsewhere. Empty: the run dir's convention, RUN/sft/model for GRPO and round 1
    # (made by the SFT stage if missing) and round k-1's merged RUN/fire/round{k-1}/model for round k.
    # The round controller passes it to round 1 only.
    init_checkpoint: str = ""


@dataclass
class JobConfig(FireVLAConfig):
    """One launched job's config: the schema plus the ``+round=k`` index (0: not a round job).
    Built by :func:`as_config`; the code reads it as attributes, section by section."""

    round: int = 0


def round_index(cfg: Any) -> int:
    """The `+round=k` value, 0 when the job is not a round job (e.g. the GRPO baseline), checked here
    only: on the composed config the key is absent unless given; on a typed object or a saved
    ``config.json`` (a dict) 0 means absent."""
    if isinstance(cfg, FireVLAConfig):
        value, rounds = getattr(cfg, "round", 0) or None, cfg.rounds
    else:
        value, rounds = cfg.get("round"), cfg.get("rounds", FireVLAConfig.rounds)
        value = (value or None) if isinstance(cfg, dict) else value
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= rounds:
        raise ValueError(f"round: expected an integer in [1, rounds={rounds}] (`+round=1`), got {value!r}")
    return value


def as_config(cfg: Any) -> JobConfig:
    """The typed config of one job, through the schema: from the composed Hydra config (``+round=k``
    included), a saved run config (a dict, e.g. ``config.json``) or a schema object. A key the
    schema lacks or a value of the wrong type fails with one error naming it."""
    if isinstance(cfg, JobConfig):
        return cfg
    if isinstance(cfg, FireVLAConfig):
        cfg = asdict(cfg)
    data = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    data["round"] = round_index(data)
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(JobConfig), data))


#: The Hydra configs. An absolute path: Hydra reads a relative ``config_path`` as a package path
#: (``pkg://conf``) when the entry is imported by name, as the ``fire-vla`` console script does.
CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


def register_configs() -> None:
    ConfigStore.instance().store(name="fire_vla_schema", node=FireVLAConfig)


def compose_config(overrides=()):
    """The composed, validated config for ``overrides`` (Hydra's compose API, no job run dir)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        return compose("fire_vla", overrides=list(overrides))
