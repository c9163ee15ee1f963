"""One validation pass over a composed config, at the entry, before any data, model or Ray work.

Hydra's structured schema already refuses unknown keys and wrong types; this pass refuses values
outside their ranges, with one ``ValueError`` naming the key and the allowed range. The ranges and
choices are written beside their fields in ``config.py`` (:func:`~recipe.fire_vla.config.knob`,
:func:`~recipe.fire_vla.config.choice`) and read from there; the FIRE knobs are checked by
:class:`fire_plugin.settings.FireSettings` itself, under the same names. Checks across fields follow.
"""

from __future__ import annotations

import json
import os
from dataclasses import fields, is_dataclass

from fire_plugin.settings import FireSettings, check_range

from .config import TINY_READER, FireVLAConfig, round_index
from .engine.training.tracking import check_trackers


def schema_fields(section=FireVLAConfig, prefix: str = ""):
    """``(dotted key, dataclass field)`` of every leaf of the schema, section by section."""
    for f in fields(section):
        if isinstance(f.default_factory, type) and is_dataclass(f.default_factory):
            yield from schema_fields(f.default_factory, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, f


#: key -> (low, high, options of :func:`fire_plugin.settings.check_range`), read from the fields.
RANGES: dict[str, tuple] = {
    key: f.metadata["range"] for key, f in schema_fields() if "range" in f.metadata and not f.metadata.get("each")
}
#: list key -> the range of each of its items.
ITEM_RANGES: dict[str, tuple] = {
    key: f.metadata["range"] for key, f in schema_fields() if "range" in f.metadata and f.metadata.get("each")
}
#: key -> allowed values (``trainer.resume`` may also be a checkpoint directory).
CHOICES: dict[str, tuple] = {
    key: f.metadata["choices"] for key, f in schema_fields() if "choices" in f.metadata and not f.metadata.get("each")
}
#: list key -> the values each of its items may take, each at most once.
ITEM_CHOICES: dict[str, tuple] = {
    key: f.metadata["choices"] for key, f in schema_fields() if "choices" in f.metadata and f.metadata.get("each")
}


def _get(cfg, key: str):
    value = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def validate_config(cfg, cpus: int | None = None) -> None:
    """Raise one ValueError for the first value outside its range (see module docstring).

    ``cfg`` is the composed config (a DictConfig or the typed dataclass); ``cpus`` defaults to
    this machine's count, which bounds ``trainer.world_size`` on CPU.
    """
    for key, (low, high, options) in RANGES.items():
        check_range(key, _get(cfg, key), low, high, **options)
    for key, allowed in CHOICES.items():
        if _get(cfg, key) not in allowed:
            raise ValueError(f"{key}: expected one of {', '.join(allowed)}, got {_get(cfg, key)!r}")
    alg = cfg.algorithm
    try:
        FireSettings.of(alg)
    except ValueError as err:
        raise ValueError(f"algorithm.{err}") from None
    for key, (low, high, options) in ITEM_RANGES.items():
        for i, item in enumerate(_get(cfg, key)):
            check_range(f"{key}[{i}]", item, low, high, **options)
    for key, allowed in ITEM_CHOICES.items():
        items = list(_get(cfg, key))
        for i, item in enumerate(items):
            if item not in allowed:
                raise ValueError(f"{key}[{i}]: expected one of {', '.join(allowed)}, got {item!r}")
            if items.index(item) != i:
                raise ValueError(f"{key}: {item} is named twice in {items}")
    check_trackers(cfg.trainer.logger)
    if cfg.model.min_pixels > cfg.model.max_pixels:
        raise ValueError(f"model.min_pixels: {cfg.model.min_pixels} exceeds model.max_pixels={cfg.model.max_pixels}")
    if cfg.data.image_size % 28:
        raise ValueError(f"data.image_size: expected a multiple of 28 (patch 14 x merge 2), got {cfg.data.image_size}")
    names = list(cfg.eval.names)
    if len(names) != 3 or len(set(names)) != 3:
        raise ValueError(f"eval.names: expected three distinct labels [reference, baseline, method], got {names}")
    if cfg.trainer.resume not in ("auto", "never") and not cfg.trainer.resume:
        raise ValueError("trainer.resume: expected auto, never or a checkpoint directory, got ''")
    round_index(cfg)
    if cfg.algorithm.kl_coef > 0:
        raise ValueError(
            f"algorithm.kl_coef: {cfg.algorithm.kl_coef} needs a frozen reference policy's log-probs, "
            "which this recipe does not keep (App. B trains without the KL term): set it to 0, "
            "or run verl's host (actor_rollout_ref.actor.use_kl_loss with its reference worker)"
        )
    _check_ablations(cfg)
    _check_tiny_base(cfg)
    _check_updates(cfg)
    _check_world(cfg, (os.cpu_count() or 1) if cpus is None else cpus)


def exit_on_invalid(cfg) -> None:
    """:func:`validate_config` for a command-line entry: one line on stderr, exit status 1."""
    try:
        validate_config(cfg)
    except ValueError as err:
        raise SystemExit(f"config error: {err}") from None


def ablations(cfg) -> dict[str, object]:
    """The ablation keys set away from the paper's choice (``algorithm.route``, ``teacher_context``,
    ``teacher_promotion``), ``{key: value}``."""
    alg = cfg.algorithm
    paper = {"route": "unresolved", "teacher_context": "privileged", "teacher_promotion": True}
    return {f"algorithm.{key}": getattr(alg, key) for key, value in paper.items() if getattr(alg, key) != value}


def _check_ablations(cfg) -> None:
    """Refuse an ablation that cannot change what the trainer does: each one chooses how PSD is
    applied, so it needs FIRE's route and PSD term with a weight above 0; teacher promotion
    needs a second round."""
    changed = ablations(cfg)
    if not changed:
        return
    alg, what = cfg.algorithm, ", ".join(f"{k}={v}" for k, v in changed.items())
    if alg.name != "fire" or "psd" not in list(alg.loss_terms) or alg.advantage != "fire_grpo":
        raise ValueError(
            f"{what}: an ablation of FIRE-VLA's PSD, but algorithm={alg.name} (advantage "
            f"{alg.advantage}, loss_terms {list(alg.loss_terms)}) has no routed PSD to ablate; "
            "use algorithm=fire"
        )
    if alg.psd_lambda == 0:
        raise ValueError(
            f"{what}: with algorithm.psd_lambda=0 the PSD term weighs nothing, so this ablation "
            "changes nothing (psd_lambda=0 is itself the no-PSD ablation: GRPO on FIRE's rounds)"
        )
    if not alg.teacher_promotion and cfg.rounds < 2:
        raise ValueError(
            "algorithm.teacher_promotion=false: with rounds=1 the only teacher is the SFT model "
            "either way; promotion needs rounds >= 2"
        )


def _check_updates(cfg) -> None:
    """An RL job's update count against the prompts a generated dataset gives it (data.rl_prompts,
    split over the rounds for FIRE-VLA), before Ray starts; a dataset read from data.root is checked
    when it is read (pipeline.train_stage)."""
    from .engine.training.schedule import num_updates

    if cfg.stage != "rl" or cfg.data.root:
        return
    fire = cfg.algorithm.name == "fire"
    prompts = cfg.data.rl_prompts // cfg.rounds if fire else cfg.data.rl_prompts
    try:
        num_updates(cfg.trainer, prompts)
    except ValueError as err:
        whose = f"data.rl_prompts={cfg.data.rl_prompts} over rounds={cfg.rounds}" if fire else "data.rl_prompts"
        raise ValueError(f"{err} ({whose})") from None


#: the random build's size keys (model.tiny_*) and where the shipped reader's config.json has each
READER_SIZES = {
    "tiny_hidden": ("text_config", "hidden_size"),
    "tiny_layers": ("text_config", "num_hidden_layers"),
    "tiny_heads": ("text_config", "num_attention_heads"),
    "tiny_kv_heads": ("text_config", "num_key_value_heads"),
    "tiny_vision_depth": ("vision_config", "depth"),
    "tiny_vision_hidden": ("vision_config", "hidden_size"),
}


def _check_tiny_base(cfg) -> None:
    """The shipped reader is there and the ``model.tiny_*`` sizes are its own: a size it does not
    have would otherwise be silently ignored (stage=pretrain builds from them instead)."""
    m = cfg.model
    if m.name != "tiny" or m.path or m.tiny_base != "reader" or cfg.stage not in ("sft", "rl"):
        return
    config = TINY_READER / "config.json"
    if not config.is_file():
        raise ValueError(
            f"model.tiny_base=reader: the shipped reading base is missing ({config}); reinstall the "
            "package, or set model.tiny_base=random"
        )
    shipped = json.loads(config.read_text())
    for key, (section, name) in READER_SIZES.items():
        if getattr(m, key) != shipped[section][name]:
            raise ValueError(
                f"model.{key}: {getattr(m, key)}, but the shipped reading base (model.tiny_base=reader, "
                f"{TINY_READER}) has {shipped[section][name]}; its sizes are fixed: leave model.{key} at "
                f"{shipped[section][name]}, or set model.tiny_base=random to build a random model of this size"
            )


def _check_world(cfg, cpus: int) -> None:
    world, responses = cfg.trainer.world_size, cfg.trainer.prompts_per_update * cfg.algorithm.group_size
    if cfg.rollout.backend == "vllm" and world != 1:
        raise ValueError(
            f"rollout.backend=vllm supports trainer.world_size=1 only (got {world}): "
            "the in-process engine joins the rank's torch.distributed world; use rollout.backend=hf "
            "for several ranks, or verl (docs/vllm.md, Limitations)"
        )
    if responses % world:
        raise ValueError(
            f"trainer.world_size: {world} ranks cannot share the {responses} responses of an update "
            f"(trainer.prompts_per_update x algorithm.group_size) evenly"
        )
    if world > cpus and _on_cpu(cfg.trainer.device):
        raise ValueError(
            f"trainer.world_size: expected at most {cpus} ranks on this machine's {cpus} CPUs "
            f"(one core per rank), got {world}"
        )


def _on_cpu(device: str) -> bool:
    """Whether ``trainer.device`` runs the job on CPUs. Asked only when the answer can refuse the
    config: it imports torch, seconds that the entry spends after Ray starts (engine/workers/cluster.py)."""
    if device != "auto":
        return device == "cpu"
    import torch

    return not torch.cuda.is_available()
