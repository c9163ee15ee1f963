"""SFT stage: teaches the format (reasoning + waypoint answer) and writes the common initial
checkpoint that GRPO and FIRE-VLA both start from (paper Sec. 4.1).

Single process on purpose: it is a plain supervised loop over a small split. Run it with
``python -m recipe.fire_vla stage=sft``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from fire_plugin.privileged import forbidden_content
from fire_plugin.reward import REWARDS, compute_score

from ...config import JobConfig
from ...files import atomic_write_json
from ...saved_config import finished_job, not_read_by, save_config
from ...tasks import Task
from ..checkpoints import checkpoint, weights
from ..models.model import load_model_and_processor
from ..models.model_card import sft_card
from ..sampling.sequences import (
    Sampling,
    collate_prompts,
    encode_prompts,
    generate,
    response_budget,
    response_logits,
    teacher_forced_batch,
    with_responses,
)
from .schedule import derive_seed, lr_lambda
from .tracking import MetricsLog

#: SFT's warm-up share before its cosine decay (the RL schedule's code, lr_lambda).
SFT_WARMUP_RATIO = 0.05
#: SFT encodes its prompts once (tokens and pixels, held in memory) when they fit in this many
#: bytes, and per step otherwise: the processor and the leak guard took 0.02 s of a 0.43 s demo step.
PROMPT_CACHE_BYTES = 2**30


def prompt_cache(processor, messages: Sequence, forbidden: Sequence) -> list[dict] | None:
    """:func:`encode_prompts` of every SFT prompt, or None when they would not fit in
    ``PROMPT_CACHE_BYTES`` (judged from the first prompt's encoding)."""
    first = encode_prompts(processor, messages[:1], forbidden[:1])[0]
    if sum(t.numel() * t.element_size() for t in first.values()) * len(messages) > PROMPT_CACHE_BYTES:
        return None
    return [first, *encode_prompts(processor, messages[1:], forbidden[1:])]


def sft_batches(num_samples: int, batch_size: int, steps: int, seed: int) -> np.ndarray:
    """``[steps, batch_size]`` sample indices: epochs of seeded permutations, each batch drawn
    from what is left of the current epoch, topped up from the next one when it runs short (a batch
    larger than the samples holds some twice)."""
    rng = np.random.default_rng(seed)
    epochs = math.ceil(steps * batch_size / num_samples)
    order = np.concatenate([rng.permutation(num_samples) for _ in range(epochs)])
    return order[: steps * batch_size].reshape(steps, batch_size)


def target_ids(tokenizer, text: str) -> list[int]:
    """Assistant-turn token ids of an SFT target, ending with ``<|im_end|>`` (the EOS)."""
    return tokenizer.encode(text, add_special_tokens=False) + [tokenizer.convert_tokens_to_ids("<|im_end|>")]


def sft_loss(model, batch: dict) -> torch.Tensor:
    """Token-mean cross-entropy on the target tokens only of a :func:`teacher_forced_batch`
    (prompt tokens are context)."""
    logits = response_logits(model, batch).float()
    ids, mask = batch["response_ids"], batch["response_mask"].float()
    nll = torch.nn.functional.cross_entropy(logits.transpose(1, 2), ids, reduction="none")
    return (nll * mask).sum() / mask.sum()


@torch.no_grad()
def format_validity(
    model,
    processor,
    messages: Sequence,
    futures: Sequence,
    temperature: float,
    max_new_tokens: int,
    seed: int,
    batch_size: int = 8,
    score_fn: Callable = compute_score,
) -> dict:
    """Fraction of format-valid answers and mean reward (``score_fn``, verl's signature) of sampled responses."""
    model.eval()
    scores, valid = [], []
    for lo in range(0, len(messages), batch_size):
        sampling = Sampling(temperature=temperature, max_new_tokens=max_new_tokens, seed=derive_seed(seed, offset=lo))
        banned = [forbidden_content(f) for f in futures[lo : lo + batch_size]]
        for resp, fut in zip(
            generate(model, processor, messages[lo : lo + batch_size], sampling, forbidden=banned),
            futures[lo : lo + batch_size],
        ):
            out = score_fn("sft-eval", resp.text, np.asarray(fut).tolist())
            scores.append(out["score"])
            valid.append(out["valid"])
    return {"valid_fraction": float(np.mean(valid)), "reward_mean": float(np.mean(scores)), "n": len(valid)}


@dataclass
class _SFTData:
    """The SFT split as the loop reads it: student prompts, what the leak guard refuses in each,
    target ids, and the prompts encoded once (:func:`prompt_cache`; None: encoded per step); with
    ``sft.reading_mix`` also each sample's teacher context c^T (:func:`reading_rows`)."""

    processor: object
    messages: list
    forbidden: list
    targets: list
    encoded: list | None
    teacher: list | None = None  # c^T of each sample, encoded (sft.reading_mix > 0)
    mix: float = 0.0
    seed: int = 0

    @classmethod
    def of(cls, cfg: JobConfig, task: Task, processor, train: Sequence) -> _SFTData:
        tok = processor.tokenizer
        messages = [task.student_context(s) for s in train]
        forbidden = [forbidden_content(s.future) for s in train]
        texts = [task.sft_target(s) for s in train]
        response_budget(tok, [s.future for s in train], cfg.rollout.max_response_tokens, "sft", texts)
        targets = [target_ids(tok, t) for t in texts]
        teacher = None
        if cfg.sft.reading_mix > 0:
            teacher_messages = [task.teacher_context(s, m) for s, m in zip(train, messages)]
            teacher = encode_prompts(processor, teacher_messages, None, privileged=True)
        encoded = prompt_cache(processor, messages, forbidden)
        return cls(processor, messages, forbidden, targets, encoded, teacher, cfg.sft.reading_mix, cfg.trainer.seed)

    def batch(self, idx, step: int = 0) -> dict:
        """The teacher-forced batch of samples ``idx``; the leak guard refuses prompts holding
        their ``forbidden`` (e.g. the answer being taught): here, or when they were encoded. The
        rows :func:`reading_rows` picks for ``step`` read the sample's c^T instead."""
        pad, targets = self.processor.tokenizer.pad_token_id, [self.targets[i] for i in idx]
        rows = reading_rows(len(idx), self.mix, derive_seed(self.seed, step=step)) if self.teacher else []
        if self.encoded is not None:
            prompts = [self.teacher[i] if r in rows else self.encoded[i] for r, i in enumerate(idx)]
            return with_responses(collate_prompts(prompts, pad), targets, pad)
        if rows:
            raise ValueError("sft.reading_mix: needs the prompts encoded once (they exceed PROMPT_CACHE_BYTES)")
        return teacher_forced_batch(
            self.processor, [self.messages[i] for i in idx], targets, forbidden=[self.forbidden[i] for i in idx]
        )


def reading_rows(batch_size: int, mix: float, seed: int) -> set[int]:
    """The rows of one SFT batch that read their sample's teacher context c^T (the same target, the
    future in ``<priv>``): ``round(mix * batch_size)`` of them, drawn from ``seed``. A replay of the
    base's reading skill, so that a reading base (model.tiny_base=reader) keeps it through SFT's
    high learning rate and the frozen teacher can read what it is shown; 0 (the default) is the
    paper's student-only SFT."""
    k = round(mix * batch_size)
    return set(np.random.default_rng(seed).choice(batch_size, k, replace=False).tolist()) if k else set()


def _train(cfg: JobConfig, model, data: _SFTData, out_dir: Path, total: int) -> tuple[float, list]:
    """``total`` SFT steps; returns the last loss and the metrics rows."""
    sft = cfg.sft
    # fused: one kernel for the whole update (2 ms instead of 7 ms a demo step on CPU)
    optimizer = torch.optim.AdamW(model.parameters(), lr=sft.lr, weight_decay=cfg.optim.weight_decay, fused=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(total, SFT_WARMUP_RATIO, "cosine"))
    log = MetricsLog.of_job(cfg, out_dir, "sft", step_key="step")
    log.truncate_after(-1)  # SFT keeps no training state: a rerun starts over, and so does its log
    last = time.perf_counter()
    model.train()
    try:
        batches = sft_batches(len(data.targets), sft.batch_size, total, cfg.trainer.seed)
        for step, idx in enumerate(tqdm(batches, desc="sft", dynamic_ncols=True, disable=not log.console)):
            batch = data.batch(idx, step)
            loss = sft_loss(model, batch)
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip))
            checkpoint.check_finite(
                f"sft step {step}",
                {"loss": loss.detach(), "grad_norm": grad_norm},
                f"the learning rate was {scheduler.get_last_lr()[0]:g} (sft.lr={sft.lr:g})",
            )
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            now = time.perf_counter()
            row = {"loss": loss.item(), "grad_norm": grad_norm, "lr": scheduler.get_last_lr()[0]}
            row["tokens"] = int(batch["attention_mask"].sum())  # prompt + target, padding excluded
            row["time_s"] = now - last  # since the last step ended: data, forward, backward, update
            log.write(step, row)
            last = now
    finally:
        log.close()
    return loss.item(), log.rows()


def run_sft(cfg: JobConfig, task: Task, init_path: str, out_dir: Path, train: Sequence, held_out: Sequence) -> dict:
    """Train on ``train`` samples' targets (``task.sft_target``), check validity on ``held_out``
    with the task's reward, save ``out_dir/model``."""
    done_file = out_dir / "done.json"
    finished = weights.trusted_summary(done_file, out_dir / "model", "weights_sha256")
    if (summary := finished_job(out_dir, cfg, finished, "sft", ignore=not_read_by(cfg))) is not None:
        return summary
    save_config(cfg, out_dir)  # only for a stage that runs, after its data loaded
    out_dir.mkdir(parents=True, exist_ok=True)
    sft, seed = cfg.sft, cfg.trainer.seed
    torch.manual_seed(seed)
    model, processor = load_model_and_processor(
        init_path, dtype=torch.float32, max_pixels=cfg.model.max_pixels, min_pixels=cfg.model.min_pixels
    )
    data = _SFTData.of(cfg, task, processor, train)
    total = sft.max_steps or sft.epochs * math.ceil(len(train) / sft.batch_size)
    start = time.perf_counter()
    final_loss, rows = _train(cfg, model, data, out_dir, total)
    n_eval = min(len(held_out), sft.eval_samples)
    check = format_validity(
        model,
        processor,
        [task.student_context(s) for s in held_out[:n_eval]],
        [s.future for s in held_out[:n_eval]],
        temperature=cfg.rollout.eval_group_temperature,
        max_new_tokens=cfg.rollout.max_response_tokens,
        seed=seed,
        score_fn=REWARDS.get(task.reward),
    )
    card = sft_card(cfg, out_dir / "model", init_path, len(train), total, rows, check)
    checkpoint.save_merged_hf(model, out_dir / "model", processor=processor, card=card)
    model_bytes = weights.dir_bytes(out_dir / "model")
    print(f"sft: merged model {out_dir / 'model'}: {model_bytes / 1e9:.2f} GB", flush=True)
    summary = {
        "steps": total,
        "train_samples": len(train),
        "final_loss": final_loss,
        "seconds": time.perf_counter() - start,
        "held_out_t0.8": check,
        "model_bytes": model_bytes,
        "weights_sha256": weights.dir_weights_hash(out_dir / "model"),
    }
    atomic_write_json(done_file, summary)
    return summary
