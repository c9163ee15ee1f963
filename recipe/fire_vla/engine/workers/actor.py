"""Actor worker: one FSDP2 rank of the trainable policy; also does rollout with its own weights.

Rollout runs on the actor's current (sharded) weights, the colocated "hybrid engine" layout,
so generation never needs a weight sync. The update takes a list of per-response items,
computes the GRPO loss for every response and the PSD term for routed ones (via the
plugin's actor-loss hook), and takes one optimizer step per call (one global batch).

With ``rollout.backend=vllm`` (one rank only, docs/vllm.md) a vLLM engine in this process
samples instead; the actor's full state dict is pushed into it before the first rollout after
each weight change (optimizer step, checkpoint load). On GPUs the engine sleeps during the
update (its weights and KV cache freed) and wakes with the next push.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence

import torch

from fire_plugin.hooks import LOSS_TERMS
from fire_plugin.losses import grpo_policy_loss
from fire_plugin.psd import PSDBatch
from fire_plugin.settings import FireSettings

from ...config import RolloutConfig
from ..checkpoints import checkpoint
from ..models.model import load_model_and_processor
from ..sampling.sequences import (
    Sampling,
    generate,
    grouped_response_logits,
    response_logits,
    teacher_forced_batch,
    token_logprobs,
    vision_token_ids,
)
from ..training.schedule import derive_seed, lr_lambda
from .dist import init_process_group, resolve_device, shard_model
from .roles import ActorRole

# Update metrics that are shares of a global total (summed over micro-batches and ranks), and
# token means with the count that weights them.
SUMMED = ("psd_loss", "psd_tokens", "response_tokens")
TOKEN_MEANS = {
    "clip_fraction": "response_tokens",
    "approx_kl": "response_tokens",
    "ratio_mean": "response_tokens",
    "ref_kl": "response_tokens",
    "psd_capped_fraction": "psd_tokens",
}


def _micro_batch_totals(sums: dict, n_micro: int) -> dict:
    """Per-rank update metrics from micro-batch sums: totals as summed (psd_loss is globally
    normalised, so micro-batch values add up), token means divided by their token count (the
    sums were weighted by it), anything else averaged over the micro-batches."""
    out = {}
    for key, value in sums.items():
        if key in SUMMED:
            out[key] = value
        elif key in TOKEN_MEANS:
            weight = sums.get(TOKEN_MEANS[key], 0.0)
            out[key] = value / weight if weight else 0.0
        else:
            out[key] = value / n_micro
    return out


def rollout_backend(rollout: RolloutConfig, world_size: int) -> str:
    """The rollout backend (its value and ``world_size`` are checked at the entry, validation.py);
    for vLLM, that it is installed, before any model is loaded."""
    if rollout.backend == "vllm":
        from ..sampling.rollout_vllm import require_vllm

        require_vllm()
    return rollout.backend


def enable_checkpointing(model) -> None:
    """transformers' activation checkpointing of every block, non-reentrant (the variant that works
    under FSDP2 and with inputs that need no grad); ``activation_checkpointing_enable`` from
    transformers 5.27, ``gradient_checkpointing_enable`` before (the engines venv's 5.10)."""
    enable = getattr(model, "activation_checkpointing_enable", None)
    if enable is not None:
        enable(activation_checkpointing_kwargs={"use_reentrant": False})
    else:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})


class ActorWorker:
    def __init__(
        self,
        role: ActorRole,
        rank: int,
        world_size: int,
        rendezvous: str,
        model_path: str,
        total_steps: int,
        threads: int = 1,
    ):
        """``threads``: torch CPU threads of this process (the group divides the cores among its roles)."""
        # FSDP2 warns on every forward that the root returns a view (the logits_to_keep slice);
        # nothing here modifies model outputs in place, so the warning carries no information.
        warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")
        self.role, self.rank, self.world_size = role, rank, world_size
        self.backend = rollout_backend(role.rollout, world_size)  # checked before any heavy set-up
        self.model_path, self.vllm, self.vllm_stale = model_path, None, True
        self.device = resolve_device(role.device)
        torch.set_num_threads(max(1, threads))
        init_process_group(rank, world_size, rendezvous, self.device)
        bf16 = self.device == "cuda"
        model, self.processor = load_model_and_processor(
            model_path,
            dtype=torch.float32,
            device=self.device,
            max_pixels=role.model.max_pixels,
            min_pixels=role.model.min_pixels,
        )
        model.config.use_cache = True
        self.checkpointing = role.gradient_checkpointing
        if self.checkpointing:  # before FSDP2 wraps the blocks it recomputes
            enable_checkpointing(model)
        # One CPU rank has nothing to shard, and FSDP2's hooks cost ~0.3 s per demo update (every
        # decode step runs them): it trains the plain module. GPUs keep FSDP2 for bf16 mixed precision.
        self.sharded = world_size > 1 or bf16
        self.model = shard_model(model, self.device, bf16) if self.sharded else model
        if self.sharded:
            # FSDP2 initialises lazily on the first *root* forward; generate() may call the vision
            # tower first, which FSDP refuses. One tiny text-only root forward settles it.
            with torch.no_grad():
                one = torch.ones((1, 1), dtype=torch.long, device=self.device)
                self.model(input_ids=one, attention_mask=one, use_cache=False)
        self._reshard()
        optim = role.optim
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=optim.lr, betas=tuple(optim.betas), weight_decay=optim.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(total_steps, optim.warmup_ratio, optim.schedule)
        )
        alg = role.algorithm
        self.loss_terms = [LOSS_TERMS.get(name)(FireSettings.of(alg)) for name in alg.loss_terms]

    def _reshard(self) -> None:
        """FSDP2 keeps the root's params unsharded after a no-grad forward; the optimizer needs them sharded."""
        if self.sharded:
            self.model.reshard()

    # ---- rollout ---------------------------------------------------------------------------

    def generate(
        self,
        messages: Sequence[Sequence[dict]],
        sampling: Sampling,
        chunk: int,
        forbidden: Sequence[Sequence[str]] | None = None,
    ) -> list:
        """Responses for this rank's prompts, ``chunk`` at a time (same count on every rank);
        ``forbidden``: per prompt, what the leak guard refuses besides the markers."""
        if self.backend == "vllm":
            return self._generate_vllm(messages, sampling, forbidden)
        self.model.eval()
        out = []
        for start in range(0, len(messages), chunk):
            seeded = Sampling(**{**sampling.__dict__, "seed": derive_seed(sampling.seed, rank=self.rank, offset=start)})
            out += generate(
                self.model,
                self.processor,
                messages[start : start + chunk],
                seeded,
                synced_gpus=self.world_size > 1,
                forbidden=None if forbidden is None else forbidden[start : start + chunk],
            )
        self._reshard()
        return out

    def _generate_vllm(self, messages, sampling: Sampling, forbidden=None) -> list:
        """vLLM takes the whole batch at once (``chunk`` does not apply)."""
        from ..sampling.rollout_vllm import VLLMRollout

        if self.vllm is None:
            role, roll = self.role, self.role.rollout
            self.vllm = VLLMRollout(
                self.model_path,
                gpu_memory_utilization=roll.gpu_memory_utilization,
                max_model_len=role.max_prompt_tokens + roll.max_response_tokens,
                seed=role.seed,
                max_pixels=role.model.max_pixels,
                min_pixels=role.model.min_pixels,
                dtype="bfloat16" if self.device == "cuda" else "float32",
                enforce_eager=roll.enforce_eager,
            )
        if self.vllm_stale:
            self.vllm.sync_weights(checkpoint.full_model_state_dict(self.model).items())
            self.vllm_stale = False
        return self.vllm.generate(self.processor, messages, sampling, forbidden)

    def generate_timed(self, messages, sampling: Sampling, chunk: int, forbidden=None) -> tuple[list, float]:
        start = time.perf_counter()
        out = self.generate(messages, sampling, chunk, forbidden)
        return out, time.perf_counter() - start

    # ---- update ----------------------------------------------------------------------------

    def _micro_loss(self, items: Sequence[dict], totals: dict) -> tuple[torch.Tensor, dict]:
        alg, temperature = self.role.algorithm, self.role.rollout.temperature
        messages, responses = [it["messages"] for it in items], [it["response_ids"] for it in items]
        forbidden = [it.get("forbidden", ()) for it in items]
        if self.checkpointing:
            # full sequences: a checkpointed block keeps no KV cache in training (transformers turns
            # use_cache off), and the shared prompt forward hands its responses the prompt's cache
            batch = teacher_forced_batch(self.processor, messages, responses, forbidden=forbidden)
            logits, ids, mask = response_logits(self.model, batch), batch["response_ids"], batch["response_mask"]
            ids, mask = ids.to(logits.device), mask.to(logits.device)
        else:  # a group's responses share one prompt forward (shared_prompt); gradients as for full sequences
            logits, ids, mask = grouped_response_logits(
                self.model, self.processor, messages, responses, forbidden=forbidden
            )  # [b, R, V]
        width = logits.shape[1]
        # the rollout's distribution: tempered softmax without the (suppressed) vision tokens
        logp = token_logprobs(logits, ids, temperature, banned_ids=vision_token_ids(self.processor.tokenizer))
        adv = torch.tensor([it["advantage"] for it in items], dtype=torch.float32, device=logits.device)
        # One optimizer step per rollout batch: the sampling policy IS the current policy, so
        # old log-probs are the current ones detached (ratio 1, exactly as a recompute gives).
        loss, metrics = grpo_policy_loss(
            logp,
            logp.detach(),
            adv,
            mask,
            clip_ratio=alg.clip_ratio,
            kl_coef=alg.kl_coef,
            normalizer=totals["response_tokens"],
        )
        metrics["grpo_loss"] = float(loss.detach())  # summed over micro-batches: the update's GRPO term
        if self.loss_terms:
            batch = PSDBatch.of_responses(
                [it["answer_mask"] for it in items],
                [it["routed"] for it in items],
                [it["group_id"] for it in items],
                totals["psd_tokens"],
                width=width,
                teacher=[
                    (it["teacher_ids"], it["teacher_logprobs"]) if it["teacher_ids"] is not None else None
                    for it in items
                ],
                top_k=alg.top_k,
                device=logits.device,
            )
            for term in self.loss_terms:
                loss, term_metrics = term(loss, logits[batch.mask].float(), batch)  # temperature-1 logits
                metrics.update(term_metrics)
        # FSDP averages gradients over ranks; the normalisers are global, so undo the mean.
        return loss * self.world_size, metrics

    def update(self, items: Sequence[dict], totals: dict, micro_batch_size: int) -> dict:
        # the colocated engine gives its GPU memory to the update (where vLLM can sleep) and gets
        # the weights back with the next push
        if self.vllm is not None and self.vllm.sleep():
            self.vllm_stale = True
        self.model.train()
        start = time.perf_counter()
        sums: dict[str, float] = {}
        where, lr = f"{self.role.algorithm.name} update {self.scheduler.last_epoch}", self.scheduler.get_last_lr()[0]
        hint = f"the learning rate was {lr:g} (optim.lr={self.role.optim.lr:g})"
        for lo in range(0, len(items), micro_batch_size):
            loss, metrics = self._micro_loss(items[lo : lo + micro_batch_size], totals)
            # the first non-finite term of the loss (its parts in the order they were added), then the sum
            checkpoint.check_finite(
                where, {**{k: v for k, v in metrics.items() if k.endswith("_loss")}, "loss": loss.detach()}, hint
            )
            loss.backward()
            for key, value in metrics.items():
                weight = float(metrics[TOKEN_MEANS[key]]) if key in TOKEN_MEANS else 1.0
                sums[key] = sums.get(key, 0.0) + float(value) * weight
        fwd_bwd = time.perf_counter() - start
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.role.optim.grad_clip)
        grad_norm = float(grad_norm.full_tensor() if hasattr(grad_norm, "full_tensor") else grad_norm)
        checkpoint.check_finite(where, {"grad_norm": grad_norm}, hint)
        self.optimizer.step()
        self.vllm_stale = True
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        n_micro = max(1, math.ceil(len(items) / micro_batch_size))
        out = _micro_batch_totals(sums, n_micro)
        out.update(
            grad_norm=grad_norm,
            lr=lr,
            actor_fwd_bwd_s=fwd_bwd,
            actor_optimizer_s=time.perf_counter() - start - fwd_bwd,
            update_s=time.perf_counter() - start,
        )
        return out

    # ---- checkpoints -----------------------------------------------------------------------

    def save(self, root: str, step: int, extra: dict, keep: int, writer: str = "") -> str:
        return str(
            checkpoint.save_training_state(
                root,
                step,
                self.model,
                self.optimizer,
                self.scheduler,
                extra,
                rank=self.rank,
                world_size=self.world_size,
                keep=keep,
                writer=writer,
            )
        )

    def load(self, path: str) -> dict:
        self.vllm_stale = True
        return checkpoint.load_training_state(path, self.model, self.optimizer, self.scheduler)

    def save_merged(self, out_dir: str, card: str | None = None) -> str:
        return str(checkpoint.save_merged_hf(self.model, out_dir, processor=self.processor, rank=self.rank, card=card))

    def close(self) -> None:
        """Shut the vLLM engine down, then this rank's process group (vLLM's shutdown may already
        have destroyed it: the two share the process's torch.distributed world)."""
        import torch.distributed as dist

        if self.vllm is not None:
            self.vllm.close()
            self.vllm = None
        if dist.is_initialized():
            dist.destroy_process_group()

    def ping(self) -> int:
        return self.rank
