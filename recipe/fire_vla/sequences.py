"""Generation and teacher-forced sequences for a Qwen2.5-VL policy (HF backend).

Prompts are chat messages; a *sequence* is the left-padded prompt batch followed by the
right-padded responses, so every response starts at the same column ``P`` and the logits
that predict response token ``j`` sit at column ``P - 1 + j``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from fire_plugin.trajectory import answer_span, answer_token_mask

from .model import chat_inputs, generation_eos_ids, response_offsets


@dataclass
class Sampling:
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 384
    seed: int = 0


@dataclass
class Response:
    token_ids: list[int]          # generated ids, up to and including the first EOS
    text: str                     # decoded without special tokens
    offsets: torch.Tensor         # [T, 2] character offsets into `text`
    finished: bool                # ended with EOS (False = cut at max_new_tokens)

    @property
    def answer_mask(self) -> torch.Tensor:
        """Tokens inside the one unambiguous answer span (paper App. B masking rules)."""
        return answer_token_mask(self.offsets, answer_span(self.text))


def _model_inputs(batch: dict) -> dict:
    keys = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
    return {k: batch[k] for k in keys if k in batch}


VISION_TOKENS = ("<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>")


def vision_token_ids(tokenizer) -> list[int]:
    """Ids a response must never contain: a sampled <|image_pad|> would be read as an image
    placeholder by the next forward (and break the image-token count)."""
    ids = [tokenizer.convert_tokens_to_ids(t) for t in VISION_TOKENS]
    return [i for i in ids if isinstance(i, int) and i != tokenizer.unk_token_id]


@torch.no_grad()
def generate(model, processor, messages: Sequence[Sequence[dict]], sampling: Sampling,
             synced_gpus: bool = False) -> list[Response]:
    """Sample one response per message list. ``synced_gpus`` keeps FSDP ranks stepping
    together until every rank has finished (otherwise a rank that stops early deadlocks
    the others' all-gathers)."""
    tok = processor.tokenizer
    device = next(model.parameters()).device
    batch = {k: v.to(device) for k, v in _model_inputs(chat_inputs(processor, messages)).items()}
    eos = generation_eos_ids(tok)
    torch.manual_seed(sampling.seed)
    do_sample = sampling.temperature > 0
    out = model.generate(
        **batch, max_new_tokens=sampling.max_new_tokens, do_sample=do_sample,
        temperature=sampling.temperature if do_sample else None, top_p=sampling.top_p if do_sample else None,
        top_k=0 if do_sample else None,   # HF's default top_k=50 would truncate the policy
        eos_token_id=eos, pad_token_id=tok.pad_token_id, synced_gpus=synced_gpus,
        suppress_tokens=vision_token_ids(tok) or None)
    prompt_len = batch["input_ids"].shape[1]
    responses = []
    for row in out[:, prompt_len:].tolist():
        ids, finished = [], False
        for t in row:
            ids.append(t)
            if t in eos:
                finished = True
                break
        text, offsets = response_offsets(tok, ids)
        responses.append(Response(ids, text, offsets, finished))
    return responses


def teacher_forced_batch(processor, messages: Sequence[Sequence[dict]],
                         responses: Sequence[Sequence[int]], pad_id: int | None = None) -> dict:
    """Prompt + response batch for a forward pass: model inputs plus ``response_ids [B, R]``,
    ``response_mask [B, R]`` and ``prompt_len`` (the column of the first response token)."""
    if len(messages) != len(responses):
        raise ValueError(f"teacher_forced_batch: {len(messages)} prompts but {len(responses)} responses")
    batch = _model_inputs(chat_inputs(processor, messages))
    pad = processor.tokenizer.pad_token_id if pad_id is None else pad_id
    width = max(1, max(len(r) for r in responses))
    resp = torch.full((len(responses), width), pad, dtype=torch.long)
    mask = torch.zeros((len(responses), width), dtype=torch.long)
    for i, r in enumerate(responses):
        resp[i, :len(r)] = torch.as_tensor(list(r), dtype=torch.long)
        mask[i, :len(r)] = 1
    out = dict(batch)
    out["input_ids"] = torch.cat([batch["input_ids"], resp], dim=1)
    out["attention_mask"] = torch.cat([batch["attention_mask"], mask], dim=1)
    if "mm_token_type_ids" in batch:   # response tokens are text tokens (type 0)
        out["mm_token_type_ids"] = torch.cat(
            [batch["mm_token_type_ids"], torch.zeros_like(resp, dtype=batch["mm_token_type_ids"].dtype)], dim=1)
    out["response_ids"], out["response_mask"] = resp, mask
    out["prompt_len"] = batch["input_ids"].shape[1]
    return out


def response_logits(model, batch: dict) -> torch.Tensor:
    """Logits ``[B, R, V]`` that predict each response token (only those columns are
    materialised, via ``logits_to_keep``, so a 150k vocabulary over a 3k prompt never is)."""
    width = batch["response_ids"].shape[1]
    device = next(model.parameters()).device
    inputs = {k: v.to(device) for k, v in _model_inputs(batch).items()}
    logits = model(**inputs, logits_to_keep=width + 1, use_cache=False).logits
    return logits[:, :-1, :]


def token_logprobs(logits: torch.Tensor, ids: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """log pi(ids) under ``softmax(logits / temperature)``, ``[B, R]``."""
    logp = torch.log_softmax(logits.float() / temperature, dim=-1)
    return logp.gather(-1, ids.to(logits.device).unsqueeze(-1)).squeeze(-1)
