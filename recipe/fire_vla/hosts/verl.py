"""FIRE-VLA in verl's v1 trainer: the trainer mode ``fire_sync`` and the privileged teacher.

Loaded through the ``verl.plugins`` entry point ``fire_vla_host`` (it needs verl's v1 trainer,
hence TransferQueue; without it only this entry point fails and ``fire_vla`` still registers).
Composition only; the math lives in :mod:`fire_plugin.integrations.verl`.

* :class:`FireTrainer` (``trainer.v1.trainer_mode=fire_sync``) is verl's synchronous trainer:
  it checks the config and the GPU count before anything starts, installs
  :class:`~fire_plugin.integrations.verl.FireActorLoss` on the actor with ``set_loss_fn`` and,
  before each actor update, puts the answer-token masks into the batch (and into the batch
  record's field list, which is what the workers fetch) and D_B (Eq. 7) into the update's extra info.
* :class:`FireReplayBuffer`: verl's synchronous replay buffer that stops the step when the
  privileged teacher failed on a prompt (verl would log it and draw new prompts).
* :class:`FireAgentLoopManager` (``actor_rollout_ref.rollout.agent.agent_loop_manager_class``)
  runs agent-loop workers whose teacher scoring sees the privileged context (Eq. 5).
"""

from __future__ import annotations

import dataclasses
import traceback
from collections.abc import Sequence
from typing import Any

import ray
import torch
import transfer_queue as tq
from tensordict import TensorDict
from verl.experimental.agent_loop.agent_loop import AgentLoopWorker
from verl.trainer.ppo.v1.agent_loop_tq import AgentLoopManagerTQ, AgentLoopWorkerTQ
from verl.trainer.ppo.v1.replay_buffer import ReplayBuffer
from verl.trainer.ppo.v1.trainer_base import TRAINER_REGISTRY, register_trainer
from verl.trainer.ppo.v1.trainer_sync import PPOTrainerSync
from verl.utils.config import omega_conf_to_dataclass

from fire_plugin.integrations.verl import (
    ANSWER_MASK_FIELD,
    NORMALIZER_KEY,
    ROUTE_FIELD,
    FireActorLoss,
    FireSettings,
    align_teacher_to_student,
    check_student_prompt,
    privileged_insert_text,
    privileged_teacher_prompt_text,
)
from fire_plugin.privileged import PrivilegedLeakError, forbidden_content
from fire_plugin.psd import routed_answer_tokens
from fire_plugin.reward import as_waypoints
from fire_plugin.trajectory import answer_span, answer_token_mask

from .verl_checks import (
    TRAINER_MODE,
    check_attention,
    check_fire_config,
    check_gpu_count,
    check_rollout_weights,
)

# Each rollout's error, tagged on its uid in TransferQueue: (error type, message, where)
ROLLOUT_ERROR_TAG = "fire_rollout_error"
TEACHER_INPUT = "privileged teacher input"


def answer_masks(tokenizer, responses: Sequence[Sequence[int]]) -> list[torch.Tensor]:
    """Bool ``[R_i]`` per response: tokens inside the answer span (paper App. B rules)."""
    from ..engine.models.model import response_offsets  # lazy: .model imports transformers

    masks = []
    for ids in responses:
        text, offsets = response_offsets(tokenizer, list(ids))
        masks.append(answer_token_mask(offsets, answer_span(text)))
    return masks


class FireReplayBuffer(ReplayBuffer):
    """verl's synchronous replay buffer, stopping the step on a failed rollout with its error.

    verl's agent loop catches every error of a rollout, marks the group ``failure`` and goes on
    (verl/trainer/ppo/v1/agent_loop_tq.py, ``_run_prompt``). A FIRE step needs every group whole
    (the router ranks groups against the batch, and a group short of responses would surface later
    as an unrelated advantage error), so a failed rollout ends the step with the worker's original
    error: a leak or a missing future as itself (a data error that would recur on every prompt),
    anything else (a teacher-server error, an aborted request, a reward exception) as a
    RuntimeError naming the original type and message.
    """

    def _sync_metadata_from_transfer_queue(self):
        super()._sync_metadata_from_transfer_queue()
        failed = self.failure_keys.get("train")
        if not failed:
            return
        tags = (tq.kv_list("train") or {}).get("train", {})
        errors = {uid: tags[uid][ROLLOUT_ERROR_TAG] for uid in sorted(failed) if ROLLOUT_ERROR_TAG in tags.get(uid, {})}
        if not errors:
            return
        teacher = {uid: error for uid, error in errors.items() if error[2] == TEACHER_INPUT}
        if teacher:
            uid, (kind, message, _) = next(iter(teacher.items()))
            error = PrivilegedLeakError if kind == PrivilegedLeakError.__name__ else ValueError
            raise error(
                f"privileged teacher input failed for {len(teacher)} prompt group(s), e.g. uid {uid}: {message}"
            )
        uid, (kind, message, _) = next(iter(errors.items()))
        raise RuntimeError(f"rollout failed for {len(errors)} prompt group(s), e.g. uid {uid}: {kind}: {message}")


class FireTrainer(PPOTrainerSync):
    """verl's synchronous PPO trainer with the FIRE actor loss and the Eq. 7 normaliser."""

    def __init__(self, config):
        check_fire_config(config)
        check_attention(config)
        check_rollout_weights(config)
        check_gpu_count(config)
        super().__init__(config)

    def _build_replay_buffer(self) -> ReplayBuffer:
        # verl's base trainer reads every mode but the literal "sync" as async (async buffer,
        # gen_batch_size 1, prompts kept in TransferQueue: verl/trainer/ppo/v1/trainer_base.py
        # lines 153, 731, 902, 912, 1004, 1499); the registry offers no other way to be sync.
        self.trainer_mode = "sync"
        sampler = self.config.trainer.v1.sampler
        batch_size = self.config.data.train_batch_size
        return FireReplayBuffer(
            trainer_mode=self.trainer_mode,
            trainer_config=self.config.trainer.v1.get("sync", {}),
            max_off_policy_threshold=sampler.max_off_policy_threshold,
            max_off_policy_strategy=sampler.max_off_policy_strategy,
            sampler_kwargs=sampler.sampler_kwargs,
            refill_fn=self._add_prompts_to_generate,
            train_batch_size=batch_size,
            gen_batch_size=self.config.data.get("gen_batch_size", None) or batch_size,
        )

    def on_init_end(self):
        super().on_init_end()
        settings = FireSettings.from_config(self.config.algorithm)
        actor_config = omega_conf_to_dataclass(self.config.actor_rollout_ref.actor)
        self.actor_rollout_wg.set_loss_fn(FireActorLoss(actor_config, settings))

    def _update_actor(self, batch, metrics: dict):
        data = tq.kv_batch_get(
            keys=batch.keys, partition_id=batch.partition_id, select_fields=["responses", ROUTE_FIELD]
        )
        responses = [row.tolist() for row in data["responses"].unbind()]
        routed = [bool((row > 0.5).any()) for row in data[ROUTE_FIELD].unbind()]
        masks = answer_masks(self.tokenizer, responses)
        normalizer = routed_answer_tokens(masks, routed)
        nested = torch.nested.as_nested_tensor([mask.to(torch.int64) for mask in masks], layout=torch.jagged)
        stored = tq.kv_batch_put(
            keys=batch.keys,
            partition_id=batch.partition_id,
            fields=TensorDict({ANSWER_MASK_FIELD: nested}, batch_size=len(batch)),
        )
        # the workers fetch only the record's listed fields, so the record must list the mask
        batch = dataclasses.replace(batch, fields=stored.fields)
        batch.extra_info[NORMALIZER_KEY] = normalizer
        metrics["fire/routed_fraction"] = sum(routed) / max(len(routed), 1)
        metrics["fire/psd_tokens"] = normalizer
        return super()._update_actor(batch, metrics)


if TRAINER_MODE not in TRAINER_REGISTRY:
    register_trainer(TRAINER_MODE)(FireTrainer)


def ground_truth_of(sample: dict) -> Any:
    """The future trajectory of a verl sample: ``reward_model.ground_truth`` (what the reward sees)."""
    reward_model = sample.get("reward_model")
    if not isinstance(reward_model, dict) or "ground_truth" not in reward_model:
        raise ValueError("privileged teacher: the sample has no reward_model.ground_truth (the future waypoints)")
    return reward_model["ground_truth"]


def teacher_prompt_ids(tokenizer, prompt_ids: Sequence[int], sample: dict, settings: FireSettings) -> list[int]:
    """Student prompt + ``<priv>`` future (Eq. 5) as token ids, after the student-side leak guard."""
    from ..engine.models.model import privileged_token_ids

    prompt_ids = [int(t) for t in prompt_ids]
    raw_prompt = sample.get("raw_prompt")
    future = as_waypoints(ground_truth_of(sample), "ground_truth")
    # the prompt as the student model receives it: its ids, decoded, and its messages
    check_student_prompt(
        tokenizer.decode(prompt_ids, skip_special_tokens=False),
        raw_prompt,
        prompt_ids,
        privileged_token_ids(tokenizer),
        forbidden_content(future, settings.decimals),
    )
    text = privileged_insert_text(raw_prompt, future, settings.decimals)
    turn_end = tokenizer.convert_tokens_to_ids(settings.turn_end_token)
    if not isinstance(turn_end, int) or tokenizer.convert_ids_to_tokens(turn_end) != settings.turn_end_token:
        raise ValueError(f"algorithm.fire.turn_end_token {settings.turn_end_token!r} is not a token of this tokenizer")
    return privileged_teacher_prompt_text(tokenizer, prompt_ids, text, turn_end)


def error_text(error: BaseException) -> str:
    """The error's message and the line that raised it (a bare ``assert`` has no message)."""
    frames = traceback.extract_tb(error.__traceback__)
    at = f" (raised at {frames[-1].filename}:{frames[-1].lineno}, in {frames[-1].name})" if frames else ""
    return f"{error}{at}"


def load_images(messages) -> None:
    """Decode every PIL image of chat ``messages`` now (``Image.load``), in place."""
    for message in messages if isinstance(messages, (list, tuple)) else []:
        content = message.get("content") if isinstance(message, dict) else None
        for part in content if isinstance(content, list) else []:
            image = part.get("image") if isinstance(part, dict) else None
            if hasattr(image, "load"):
                image.load()


class FireAgentLoopWorker(AgentLoopWorkerTQ.__ray_actor_class__):
    """verl's TransferQueue agent-loop worker whose teacher scores ``c^T + response``, which
    tags each rollout's error on its uid (:class:`FireReplayBuffer` stops the step with it) and
    decodes a prompt's images before its concurrent rollouts read them."""

    def __init__(self, *args, **kwargs):
        # AgentLoopWorkerTQ.__init__ itself, less its zero-argument super(): as a Ray actor this
        # subclass of a @ray.remote class's original travels to its worker by value, and there
        # the base's super() cell no longer matches the instance's class (TypeError: super(type,
        # obj): obj must be an instance or subtype of type; seen in verl's main_ppo on CPU).
        AgentLoopWorker.__init__(self, *args, **kwargs)
        tq.init()
        self.background_tasks = set()

    async def _run_prompt(self, prompt: dict, *args, **kwargs) -> None:
        # verl runs a prompt's rollout.n agent loops concurrently on the same messages, and each
        # decodes their images in an executor thread (RLHFDataset.process_multi_modal_info). The
        # dataset opens them lazily (Image.open on the parquet bytes), and PIL's lazy load is not
        # thread-safe: two threads loading one PNG fail with a bare AssertionError (PngImagePlugin
        # load_end), seen here on every step with n >= 2. Decoding them once, first, removes the race.
        load_images(prompt.get("raw_prompt"))
        return await super()._run_prompt(prompt, *args, **kwargs)

    async def _run_agent_loop(self, sampling_params, trajectory, *args, **kwargs):
        try:
            return await super()._run_agent_loop(sampling_params, trajectory, *args, **kwargs)
        except Exception as error:
            where = getattr(error, "fire_where", "rollout")
            await tq.async_kv_put(
                key=kwargs["uid"],
                partition_id="val" if trajectory.get("validate") else "train",
                tag={ROLLOUT_ERROR_TAG: (type(error).__name__, error_text(error), where)},
            )
            raise

    async def _compute_teacher_logprobs(self, output, prompt_ids, response_ids, validate, sample_kwargs=None):
        if not self.distillation_enabled or validate:
            return
        sample = sample_kwargs or {}
        try:
            teacher_prompt = teacher_prompt_ids(
                self.tokenizer, prompt_ids, sample, FireSettings.from_config(self.config.algorithm)
            )
        except ValueError as error:  # PrivilegedLeakError is one: FireReplayBuffer raises it as itself
            error.fire_where = TEACHER_INPUT
            raise
        routing_key = sample.get(self.teacher_key)
        routing_key = routing_key.item() if hasattr(routing_key, "item") else routing_key
        ids, logprobs = await self.teacher_server_manager.compute_teacher_logprobs_single(
            sequence_ids=teacher_prompt + [int(t) for t in response_ids],
            multi_modal_data=output.multi_modal_data,
            mm_processor_kwargs=output.mm_processor_kwargs,
            mm_processor_output=getattr(output, "mm_processor_output", None),
            routing_key=routing_key,
        )
        ids, logprobs = align_teacher_to_student(ids, logprobs, len(prompt_ids), len(teacher_prompt))
        output.extra_fields["teacher_ids"] = ids
        output.extra_fields["teacher_logprobs"] = logprobs


class FireAgentLoopManager(AgentLoopManagerTQ):
    """verl's TransferQueue agent-loop manager, running :class:`FireAgentLoopWorker` actors."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.agent_loop_workers_class = ray.remote(FireAgentLoopWorker)
