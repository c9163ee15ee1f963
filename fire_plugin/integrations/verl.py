"""FIRE-VLA inside verl 0.9: registrations into verl's own extension points.

Loaded by verl itself through the ``verl.plugins`` entry point (``import verl`` loads it), so a
verl user selects everything by config:

* reward      ``reward.custom_reward_function.path=pkg://fire_plugin.integrations.verl``,
              ``.name=compute_score`` (Eq. 1 through :class:`~fire_plugin.hooks.ScoreFunctionReward`);
* advantage   ``algorithm.adv_estimator=fire_grpo`` (Eq. 2-4 through :class:`~fire_plugin.hooks.FireAdvantage`);
* PSD         ``distillation.distillation_loss.loss_mode=fire_psd``: registered in verl's
              distillation-loss registry only for its settings (teacher top-k requests); the term
              itself is :class:`FireActorLoss`, verl's ``ppo_loss`` wrapped with Eq. 6-8 and
              installed with the actor's ``set_loss_fn`` (see docs/verl.md for why);
* teacher     :func:`privileged_teacher_prompt_text` / :func:`align_teacher_to_student` build the
              privileged teacher sequence for verl's teacher scoring (used by recipe.fire_vla.hosts.verl).

How the route reaches the actor: verl keeps only an estimator's two outputs, ``advantages`` and
``returns``. GRPO has no critic, so ``fire_grpo`` puts z_i (Eq. 4), broadcast over the response
tokens, in ``returns`` (:data:`ROUTE_FIELD`); verl stores it with the batch and ships it to the
actor with every micro-batch.
"""

from __future__ import annotations

import functools
import warnings
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch
from verl.trainer.distillation.losses import (
    DISTILLATION_LOSS_REGISTRY,
    DistillationLossSettings,
    register_distillation_loss,
)
from verl.trainer.ppo import core_algos
from verl.utils import tensordict_utils as tu
from verl.utils.metric import AggregationType, Metric
from verl.utils.ulysses import get_ulysses_sequence_parallel_world_size
from verl.workers.utils.losses import ppo_loss
from verl.workers.utils.padding import no_padding_2_padding

from .. import settings
from ..hooks import FireAdvantage, PSDLossTerm, ScoreFunctionReward
from ..privileged import assert_no_leak, privileged_text
from ..psd import PSDBatch
from ..reward import as_waypoints

ESTIMATOR = "fire_grpo"
PSD_LOSS_MODE = "fire_psd"
ROUTE_FIELD = "returns"  # per-token z_i written by fire_grpo
ANSWER_MASK_FIELD = "fire_answer_mask"  # per-token answer mask [R_i], put by the host trainer
NORMALIZER_KEY = "fire_psd_normalizer"  # D_B of the actor minibatch, a non-tensor batch entry
PSD_DIV_KEY = "fire_psd_div"  # per-token capped JSD, from the logits-processor pass


#: ``algorithm.fire`` names of the previous release -> the shared names; read for one more release.
DEPRECATED_NAMES = {
    "quantile": "route_quantile",
    "min_valid": "route_min_valid",
    "eps": "adv_eps",
    "lam": "psd_lambda",
    "beta": "jsd_beta",
    "cap": "jsd_cap",
}


@dataclass(frozen=True)
class FireSettings(settings.FireSettings):
    """``algorithm.fire`` of a verl config: the shared FIRE knobs (:class:`fire_plugin.settings.FireSettings`,
    the same names and paper defaults as the recipe's ``algorithm.<name>``) plus the verl host's own.
    The teacher's top-k is verl's ``distillation.distillation_loss.topk``."""

    decimals: int = 2
    turn_end_token: str = "<|im_end|>"

    @classmethod
    def from_config(cls, algorithm_config: Any) -> FireSettings:
        section = _config_get(algorithm_config, "fire") or {}
        section = {key: section[key] for key in section}
        for old, new in DEPRECATED_NAMES.items():
            if old in section:
                if new in section:
                    raise ValueError(f"algorithm.fire: both {old!r} (deprecated) and {new!r} are set; keep {new!r}")
                warnings.warn(
                    f"algorithm.fire.{old} is deprecated and will be removed in the next release: "
                    f"use algorithm.fire.{new}",
                    FutureWarning,
                    stacklevel=2,
                )
                section[new] = section.pop(old)
        known = {f.name for f in fields(cls)} - {"top_k"}
        unknown = sorted(set(section) - known)
        if unknown:
            raise ValueError(f"algorithm.fire: unknown keys {unknown}; known: {sorted(known)}")
        try:
            return cls(**section)
        except ValueError as err:
            raise ValueError(f"algorithm.fire.{err}") from None


def _config_get(config: Any, key: str, default: Any = None) -> Any:
    """``config.key`` for a DictConfig, dict or verl dataclass config; ``default`` if absent."""
    if config is None:
        return default
    if isinstance(config, dict) or hasattr(config, "keys"):
        return config.get(key, default)
    return getattr(config, key, default)


def _register_once(registry: dict, name: str, register, fn):
    """Register ``fn`` unless ``name`` is taken: a module re-executed from a file path (verl's
    ``load_module``) must not fail on the registration the first copy already made."""
    return fn if name in registry else register(fn)


# ---- reward (Eq. 1) ------------------------------------------------------------------------


@functools.cache
def _reward_hook(name: str) -> ScoreFunctionReward:
    return ScoreFunctionReward(name)


def compute_score(
    data_source: str,
    solution_str: str,
    ground_truth: Any,
    extra_info: dict | None = None,
    reward_name: str = "trajectory",
    **kwargs,
) -> dict:
    """verl's custom-reward signature: ``{"score", "valid", ...extras}`` for one response.

    ``reward_name`` (set through ``reward.custom_reward_function.reward_kwargs``) picks a reward
    from :data:`fire_plugin.reward.REWARDS`. ``fire_grpo`` reads validity back as ``score > 0``,
    which holds for Eq. 1 (every parsed answer scores ``1 / (1 + msd) > 0``, invalid ones 0).
    """
    out = _reward_hook(reward_name)([solution_str], [ground_truth], [data_source], [extra_info])
    result = {"score": float(out.scores[0]), "valid": bool(out.valid[0])}
    result.update({key: values[0] for key, values in out.extras.items()})
    return result


# ---- advantage + route (Eq. 2-4) -------------------------------------------------------------


def _group_rows(index: Sequence[Any], active: torch.Tensor) -> torch.Tensor:
    """``[N, G]`` batch rows of each uid group (first-appearance order) among ``active`` rows."""
    groups: dict[Any, list[int]] = {}
    for row, uid in enumerate(index):
        if bool(active[row]):
            groups.setdefault(uid, []).append(row)
    if not groups:
        raise ValueError("fire_grpo: the batch has no response with response tokens")
    sizes = sorted({len(rows) for rows in groups.values()})
    if len(sizes) != 1:
        raise ValueError(f"fire_grpo: every uid group needs the same number of responses, got sizes {sizes}")
    return torch.tensor(list(groups.values()), dtype=torch.long)


def compute_fire_grpo_advantage(
    token_level_rewards: torch.Tensor,
    response_mask: torch.Tensor,
    index: Sequence[Any] | None = None,
    config: Any = None,
    **kwargs,
) -> tuple[torch.Tensor, torch.Tensor]:
    """verl advantage estimator ``fire_grpo``: ``(advantages, route)``, each ``[B, T]``.

    GRPO advantages (Eq. 2) per ``uid`` group and the batch-relative route z_i (Eq. 3-4) from
    :class:`FireAdvantage`, on the whole batch verl passes (all groups of the step). Rows whose
    response mask is empty (verl's DP padding samples) are no rollout: advantage 0, not routed,
    and kept out of the percentiles. ``route`` is z_i as 0/1 on the response tokens; verl stores
    it as ``returns`` (:data:`ROUTE_FIELD`).
    """
    settings = FireSettings.from_config(config)
    if _config_get(config, "use_kl_in_reward", False):
        raise ValueError("fire_grpo: algorithm.use_kl_in_reward must be false (validity is read from the reward)")
    if _config_get(config, "norm_adv_by_std_in_grpo", True) is False:
        raise ValueError("fire_grpo: Eq. 2 divides by the group std; set algorithm.norm_adv_by_std_in_grpo=true")
    if token_level_rewards.ndim != 2 or tuple(token_level_rewards.shape) != tuple(response_mask.shape):
        raise ValueError(
            f"fire_grpo: token_level_rewards {tuple(token_level_rewards.shape)} and response_mask "
            f"{tuple(response_mask.shape)} must both be [B, T]"
        )
    if index is None or len(index) != token_level_rewards.shape[0]:
        raise ValueError("fire_grpo: needs one uid per response (data.non_tensor_batch['uid'])")
    rows = _group_rows(index, response_mask.sum(dim=-1) > 0)
    scores = token_level_rewards.detach().sum(dim=-1).to(torch.float64).cpu()
    rewards = scores[rows]
    # route=random draws per step; verl's uids are fresh per step, so a hash of them seeds the draw
    seed = zlib.crc32("\x00".join(map(str, index)).encode())
    out = FireAdvantage(settings)(rewards, rewards > 0, seed=seed)
    batch = token_level_rewards.shape[0]
    advantage = torch.zeros(batch, dtype=torch.float64)
    advantage[rows.flatten()] = out.advantages.flatten()
    routed = torch.zeros(batch, dtype=torch.bool)
    routed[rows.flatten()] = out.routed[:, None].expand_as(rows).flatten()
    mask = response_mask.to(token_level_rewards.dtype)
    device, dtype = token_level_rewards.device, token_level_rewards.dtype
    return advantage.to(device, dtype)[:, None] * mask, routed.to(device, dtype)[:, None] * mask


_register_once(
    core_algos.ADV_ESTIMATOR_REGISTRY, ESTIMATOR, core_algos.register_adv_est(ESTIMATOR), compute_fire_grpo_advantage
)


# ---- PSD term (Eq. 6-8) in the actor loss ---------------------------------------------------


def _fire_psd_outside_fire_loss(config, distillation_config, model_output, data):
    """verl calls a registered top-k loss only from its own ``distillation_ppo_loss``, whose
    logits processor is the hard-wired forward KL: reaching here means FireActorLoss is not installed."""
    raise ValueError(
        "distillation_loss.loss_mode=fire_psd runs inside FireActorLoss; select the FIRE trainer "
        "(trainer.v1.trainer_mode=fire_sync), which installs it with set_loss_fn"
    )


_register_once(
    DISTILLATION_LOSS_REGISTRY,
    PSD_LOSS_MODE,
    register_distillation_loss(DistillationLossSettings(names=PSD_LOSS_MODE, use_topk=True)),
    _fire_psd_outside_fire_loss,
)


def _response_layout(data) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: the flat row of the logits that predict its first response token, and R_i.

    Same layout as verl's ``no_padding_2_padding``: sequences are packed prompt + response and
    the row predicting response token r of sample i is ``offset_i + P_i - 1 + r``.
    """
    prompts, responses = data["prompts"], data["responses"]
    if prompts.is_nested:
        prompt_lens, response_lens = prompts.offsets().diff(), responses.offsets().diff()
    else:
        attention = data["attention_mask"]
        width = prompts.shape[1]
        prompt_lens, response_lens = attention[:, :width].sum(dim=1), attention[:, width:].sum(dim=1)
    ends = (prompt_lens + response_lens).cumsum(dim=0)
    return (ends - response_lens - 1).long(), response_lens.long()


def _per_sample(tensor: torch.Tensor, lengths: torch.Tensor, name: str) -> list[torch.Tensor]:
    """Rows of a response-aligned field (nested ``[B, R_i]`` or padded ``[B, >=R_i]``)."""
    rows = list(tensor.unbind()) if tensor.is_nested else [tensor[i, :n] for i, n in enumerate(lengths.tolist())]
    for i, (row, n) in enumerate(zip(rows, lengths.tolist())):
        if row.shape[0] < n:
            raise ValueError(f"{name}: sample {i} has {row.shape[0]} entries for {n} response tokens")
    return [row[:n] for row, n in zip(rows, lengths.tolist())]


def _routed_answer_rows(data) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """(answer masks per sample, routed[B], flat logits rows of the routed answer tokens)."""
    if ANSWER_MASK_FIELD not in data.keys():
        raise ValueError(
            f"FIRE actor loss: the batch lacks {ANSWER_MASK_FIELD!r}; the FIRE trainer "
            "(trainer.v1.trainer_mode=fire_sync) puts it before the actor update"
        )
    starts, lengths = _response_layout(data)
    answers = [row.bool() for row in _per_sample(data[ANSWER_MASK_FIELD], lengths, ANSWER_MASK_FIELD)]
    routed = torch.tensor(
        [bool((row > 0.5).any()) for row in _per_sample(data[ROUTE_FIELD], lengths, ROUTE_FIELD)], dtype=torch.bool
    )
    flat = [
        start + torch.nonzero(mask.cpu(), as_tuple=True)[0]
        for start, mask, z in zip(starts.tolist(), answers, routed.tolist())
        if z
    ]
    rows = torch.cat(flat) if flat else torch.zeros(0, dtype=torch.long)
    return answers, routed, rows


def _group_ids(data, batch: int) -> torch.Tensor:
    uids = data["uid"] if "uid" in data.keys() else None
    if uids is None:
        return torch.arange(batch)
    uids = uids.tolist() if hasattr(uids, "tolist") else list(uids)
    first: dict[Any, int] = {}
    return torch.tensor([first.setdefault(uid, len(first)) for uid in uids], dtype=torch.long)


class FireActorLoss:
    """verl actor loss for FIRE-VLA: verl's ``ppo_loss`` (the GRPO part) + ``lam * z_B * L_PSD``.

    verl calls an actor loss twice per micro-batch when ``distillation_use_topk`` is on:
    first as the logits processor (``student_logits`` [1, nnz, V]), which must return per-token
    tensors, then as the loss (``model_output``, ``data``). The first call computes the capped
    JSD (Eq. 6) at the routed answer tokens; the second aggregates it (Eq. 7, normaliser D_B of
    the whole minibatch from :data:`NORMALIZER_KEY`) and adds it to the GRPO loss (Eq. 8).
    Like verl's own terms the PSD term is scaled by the DP size, because the optimiser averages
    gradients over DP ranks; the micro-batch losses then add up to Eq. 7 over all ranks.
    """

    def __init__(self, actor_config: Any, fire: settings.FireSettings = settings.PAPER):
        self.actor_config = actor_config
        self.term = PSDLossTerm(fire)

    def __call__(
        self,
        model_output: dict | None = None,
        data=None,
        dp_group=None,
        student_logits: torch.Tensor | None = None,
        data_format: str = "thd",
    ):
        if student_logits is not None:
            return {PSD_DIV_KEY: self.token_divergence(student_logits, data, data_format)}
        return self.loss(model_output, data, dp_group)

    def token_divergence(self, student_logits: torch.Tensor, data, data_format: str = "thd") -> torch.Tensor:
        """``[1, nnz]``: Eq. 6 at the routed answer tokens, 0 elsewhere (logits at temperature 1)."""
        if data_format != "thd" or get_ulysses_sequence_parallel_world_size() > 1:
            raise ValueError("FIRE actor loss: needs packed (thd) micro-batches without Ulysses sequence parallelism")
        teacher_ids, teacher_logprobs = data["teacher_ids"], data["teacher_logprobs"]
        if not (teacher_ids.is_nested and teacher_logprobs.is_nested):
            raise ValueError("FIRE actor loss: teacher_ids/teacher_logprobs must be nested [B, L_i, k] tensors")
        teacher_ids, teacher_logprobs = teacher_ids.values(), teacher_logprobs.values()
        if student_logits.ndim != 3 or tuple(student_logits.shape[:2]) != (1, teacher_ids.shape[0]):
            raise ValueError(
                f"FIRE actor loss: student logits {tuple(student_logits.shape)} do not match "
                f"{teacher_ids.shape[0]} packed tokens"
            )
        _, _, rows = _routed_answer_rows(data)
        rows = rows.to(student_logits.device)
        logits = student_logits[0, rows] * self._temperature(data, rows, student_logits)
        out = student_logits.new_zeros(student_logits.shape[1], dtype=torch.float32)
        if rows.numel():
            div = self.term.token_divergence(logits, teacher_ids[rows].long(), teacher_logprobs[rows])
            out = out.index_put((rows,), div.float())
        else:
            out = out + student_logits.sum() * 0.0  # same backward graph on every rank
        return out[None]

    @staticmethod
    def _temperature(data, rows: torch.Tensor, logits: torch.Tensor) -> torch.Tensor | float:
        """verl divides the logits by the rollout temperature; Eq. 6 uses temperature 1."""
        temperature = tu.get_non_tensor_data(data=data, key="temperature", default=1.0)
        if not isinstance(temperature, torch.Tensor):
            return float(temperature)
        starts, lengths = _response_layout(data)
        sequence_ends = (starts + lengths + 1).cpu()
        sample_of_row = torch.bucketize(rows.cpu(), sequence_ends, right=True)
        return temperature.to(logits.device, torch.float32)[sample_of_row.to(logits.device)][:, None]

    def loss(self, model_output: dict, data, dp_group=None) -> tuple[torch.Tensor, dict]:
        policy_loss, metrics = ppo_loss(self.actor_config, model_output, data, dp_group)
        if PSD_DIV_KEY not in model_output:
            raise ValueError(
                "FIRE actor loss: no PSD divergences in the model output; set "
                "distillation.enabled=true with distillation_loss.loss_mode=fire_psd"
            )
        normalizer = tu.get_non_tensor_data(data=data, key=NORMALIZER_KEY, default=None)
        if normalizer is None:
            raise ValueError(f"FIRE actor loss: the batch lacks {NORMALIZER_KEY!r} (D_B of the minibatch)")
        token_div = no_padding_2_padding(model_output[PSD_DIV_KEY], data)
        answers, routed, _ = _routed_answer_rows(data)
        batch = PSDBatch.of_responses(
            answers,
            routed.tolist(),
            _group_ids(data, len(answers)),
            float(normalizer),
            width=token_div.shape[1],
            device=token_div.device,
        )
        dp_size = int(tu.get_non_tensor_data(data=data, key="dp_size", default=1))
        loss, psd = self.term.aggregate(policy_loss, token_div, batch, scale=float(dp_size))
        metrics["actor/fire_psd_loss"] = Metric(value=psd["psd_loss"] * dp_size, aggregation=AggregationType.SUM)
        metrics["actor/fire_psd_tokens"] = Metric(value=float(psd["psd_tokens"]), aggregation=AggregationType.SUM)
        metrics["actor/fire_psd_capped_fraction"] = Metric(
            value=psd["psd_capped_fraction"], aggregation=AggregationType.MEAN
        )
        return loss, metrics


# ---- privileged teacher sequence (Eq. 5) for verl's teacher scoring ---------------------------


def privileged_insert_text(raw_prompt: Any, future: Any, decimals: int = 2) -> str:
    """The text that :func:`fire_plugin.privileged.teacher_messages` appends to the last user
    turn: ``"\\n<priv>...</priv>"`` after string content, ``"<priv>...</priv>"`` as a new part
    after multimodal (list) content."""
    content = None
    for message in reversed(list(raw_prompt or [])):
        if isinstance(message, dict) and message.get("role") == "user":
            content = message.get("content")
            break
    separator = "" if isinstance(content, (list, tuple)) else "\n"
    return separator + privileged_text(as_waypoints(future, "ground_truth"), decimals)


def _last_turn_end(prompt_ids: Sequence[int], turn_end_id: int) -> int:
    ends = [i for i, t in enumerate(prompt_ids) if int(t) == int(turn_end_id)]
    if not ends:
        raise ValueError(f"privileged_teacher_prompt: the student prompt has no turn-end token {turn_end_id}")
    return ends[-1]


def privileged_teacher_prompt(prompt_ids: Sequence[int], privileged_ids: Sequence[int], turn_end_id: int) -> list[int]:
    """Teacher prompt ids: the student prompt with ``privileged_ids`` spliced in just before the
    last ``turn_end_id`` (the end of the last user turn, before the assistant header)."""
    prompt = [int(t) for t in prompt_ids]
    if not privileged_ids:
        raise ValueError("privileged_teacher_prompt: privileged_ids is empty")
    at = _last_turn_end(prompt, turn_end_id)
    return prompt[:at] + [int(t) for t in privileged_ids] + prompt[at:]


def privileged_teacher_prompt_text(
    tokenizer, prompt_ids: Sequence[int], privileged_text: str, turn_end_id: int
) -> list[int]:
    """:func:`privileged_teacher_prompt` with the join tokenized as one text: the student prompt
    up to its last turn end is decoded, ``privileged_text`` appended and the two encoded together,
    then the rest of the ids follow. A BPE merges across the join (Qwen's merges make the
    prompt's final "." and "<priv>"'s "<" one token), so these are the ids of the teacher
    messages tokenized in one piece, as the recipe tokenizes them. ``tokenizer``: anything with
    Hugging Face's ``encode``/``decode``."""
    if not privileged_text:
        raise ValueError("privileged_teacher_prompt_text: privileged_text is empty")
    prompt = [int(t) for t in prompt_ids]
    at = _last_turn_end(prompt, turn_end_id)
    head = tokenizer.decode(prompt[:at], skip_special_tokens=False, clean_up_tokenization_spaces=False)
    return [int(t) for t in tokenizer.encode(head + privileged_text, add_special_tokens=False)] + prompt[at:]


def align_teacher_to_student(
    teacher_ids: torch.Tensor, teacher_logprobs: torch.Tensor, student_prompt_len: int, teacher_prompt_len: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher rows re-indexed to the student sequence ``[P_S + R, k]``.

    verl's teacher returns one row per token of ``teacher prompt + response`` where row t holds
    the distribution of token t+1. The row predicting response token r is ``P_T - 1 + r`` in the
    teacher sequence and ``P_S - 1 + r`` in the student's, so we keep rows ``[0, P_S - 1)`` (prompt
    positions, never in the response mask) and ``[P_T - 1, P_T + R)``.
    """
    if tuple(teacher_ids.shape) != tuple(teacher_logprobs.shape) or teacher_ids.ndim != 2:
        raise ValueError(
            f"align_teacher_to_student: ids {tuple(teacher_ids.shape)} and logprobs "
            f"{tuple(teacher_logprobs.shape)} must both be [L, k]"
        )
    if not 1 <= student_prompt_len <= teacher_prompt_len <= teacher_ids.shape[0]:
        raise ValueError(
            f"align_teacher_to_student: need 1 <= P_S ({student_prompt_len}) <= P_T "
            f"({teacher_prompt_len}) <= rows ({teacher_ids.shape[0]})"
        )
    keep = torch.cat([torch.arange(student_prompt_len - 1), torch.arange(teacher_prompt_len - 1, teacher_ids.shape[0])])
    return teacher_ids[keep], teacher_logprobs[keep]


def check_student_prompt(
    prompt_text: str,
    raw_prompt: Any = None,
    prompt_ids: Sequence[int] | None = None,
    marker_ids: Sequence[int | Sequence[int]] = (),
    forbidden: Sequence[str] = (),
) -> None:
    """Leak guard on the student side: no ``<priv>``/``</priv>`` (nor ``forbidden``, e.g. the
    sample's formatted future) in the messages or the decoded prompt, and no marker id sequence
    (``marker_ids``: one id or a sequence of ids per marker) in the prompt ids."""
    assert_no_leak(raw_prompt, forbidden=forbidden)
    assert_no_leak(prompt_text, token_ids=prompt_ids, privileged_token_ids=marker_ids, forbidden=forbidden)
