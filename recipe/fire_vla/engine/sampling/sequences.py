"""Generation and teacher-forced sequences for a Qwen2.5-VL policy (HF backend).

Prompts are chat messages; a *sequence* is the left-padded prompt batch followed by the
right-padded responses, so every response starts at the same column ``P`` and the logits
that predict response token ``j`` sit at column ``P - 1 + j``.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch

from fire_plugin.privileged import assert_no_leak, forbidden_content
from fire_plugin.trajectory import answer_span, answer_token_mask, format_answer

from ..models.causal_chunks import query_chunked_attention
from ..models.common_prefix import MIN_PREFIX, common_prefix_length, prefix_shared_logits
from ..models.model import chat_inputs, generation_eos_ids, is_checkpointing, response_offsets
from ..models.patch_embed import patch_embed_as_matmul
from ..models.tail_queries import last_layer_tail
from .shared_prompt import continuation_logits, distinct_prompts, merged_forbidden, sample


@dataclass
class Sampling:
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 384
    seed: int = 0


@dataclass
class Response:
    token_ids: list[int]  # generated ids, up to and including the first EOS
    text: str  # decoded without special tokens
    offsets: torch.Tensor  # [T, 2] character offsets into `text`
    finished: bool  # ended with EOS (False = cut at max_new_tokens)

    @property
    def answer_mask(self) -> torch.Tensor:
        """Tokens inside the one unambiguous answer span (paper App. B masking rules)."""
        return answer_token_mask(self.offsets, answer_span(self.text))


def answer_mask_of(tokenizer, token_ids: Sequence[int]) -> torch.Tensor:
    """The answer-token mask ``[T]`` of a token sequence (a response or a target), as for a rollout."""
    text, offsets = response_offsets(tokenizer, token_ids)
    return answer_token_mask(offsets, answer_span(text))


def _model_inputs(batch: dict) -> dict:
    keys = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
    return {k: batch[k] for k in keys if k in batch}


VISION_TOKENS = ("<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>")


def vision_token_ids(tokenizer) -> list[int]:
    """Ids a response must never contain: a sampled <|image_pad|> would be read as an image
    placeholder by the next forward (and break the image-token count)."""
    ids = [tokenizer.convert_tokens_to_ids(t) for t in VISION_TOKENS]
    return [i for i in ids if isinstance(i, int) and i != tokenizer.unk_token_id]


def generation_settings(sampling: Sampling, tokenizer) -> dict:
    """Every knob of one :func:`generate` call: exactly the distribution the update's log-probs use
    (:func:`token_logprobs`): softmax(logits / temperature) without the vision tokens; no top-k
    (0), no repetition penalty (1.0), ``top_p`` as configured (1.0 = none). temperature 0 is
    greedy (sampling knobs at HF's neutral values). Evaluation saves this dict as what was used."""
    do_sample = sampling.temperature > 0
    return {
        "do_sample": do_sample,
        "temperature": float(sampling.temperature) if do_sample else 1.0,
        "top_p": float(sampling.top_p) if do_sample else 1.0,
        "top_k": 0 if do_sample else 50,
        "repetition_penalty": 1.0,
        "max_new_tokens": int(sampling.max_new_tokens),
        "eos_token_id": generation_eos_ids(tokenizer),
        "pad_token_id": tokenizer.pad_token_id,
        "suppress_tokens": vision_token_ids(tokenizer) or None,
    }


@torch.no_grad()
def generate(
    model,
    processor,
    messages: Sequence[Sequence[dict]],
    sampling: Sampling,
    synced_gpus: bool = False,
    forbidden: Sequence[Sequence[str]] | None = None,
    privileged: bool = False,
) -> list[Response]:
    """Sample one response per message list; equal consecutive message lists (a group's G copies)
    share one prompt forward (:mod:`.shared_prompt`). ``synced_gpus`` keeps FSDP ranks stepping
    together until every rank has finished (otherwise a rank that stops early deadlocks the
    others' all-gathers). ``forbidden``: per prompt, what the leak guard refuses besides the
    markers (see ``model.chat_inputs``); ``privileged``: the prompts are the teacher's c^T.

    The sampler reads only :func:`generation_settings`: the checkpoint's ``generation_config.json``
    (a real Qwen2.5-VL carries repetition_penalty 1.05, top_k 1, top_p 0.001) never shapes the samples."""
    tok = processor.tokenizer
    device = next(model.parameters()).device
    prompts, index = distinct_prompts(messages)
    inputs = chat_inputs(processor, prompts, forbidden=merged_forbidden(forbidden, index), privileged=privileged)
    batch = {k: v.to(device) for k, v in _model_inputs(inputs).items()}
    settings = generation_settings(sampling, tok)
    rows = sample(
        model,
        batch,
        index,
        temperature=settings["temperature"] if settings["do_sample"] else 0.0,
        top_p=settings["top_p"],
        max_new_tokens=settings["max_new_tokens"],
        eos_ids=settings["eos_token_id"],
        pad_id=settings["pad_token_id"],
        banned_ids=settings["suppress_tokens"] or (),
        seed=sampling.seed,
        synced_gpus=synced_gpus,
    )
    eos = set(settings["eos_token_id"])
    responses = []
    for ids in rows:
        text, offsets = response_offsets(tok, ids)
        responses.append(Response(ids, text, offsets, bool(ids) and ids[-1] in eos))
    return responses


def grouped_response_logits(
    model,
    processor,
    messages: Sequence[Sequence[dict]],
    responses: Sequence[Sequence[int]],
    forbidden: Sequence[Sequence[str]] | None = None,
    privileged: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(logits [B, R, V], response_ids [B, R], response_mask [B, R])``: what
    ``response_logits(model, teacher_forced_batch(...))`` gives, with each run of equal consecutive
    prompts forwarded once (:mod:`.shared_prompt`). Gradients flow as through the full sequences."""
    if len(messages) != len(responses):
        raise ValueError(f"grouped_response_logits: {len(messages)} prompts but {len(responses)} responses")
    device = next(model.parameters()).device
    prompts, index = distinct_prompts(messages)
    inputs = chat_inputs(processor, prompts, forbidden=merged_forbidden(forbidden, index), privileged=privileged)
    batch = {k: v.to(device) for k, v in _model_inputs(inputs).items()}
    ids, mask = pad_responses(responses, processor.tokenizer.pad_token_id)
    ids, mask = ids.to(device), mask.to(device)
    with query_chunked_attention(model), patch_embed_as_matmul(model):
        return continuation_logits(model, batch, index, ids, mask), ids, mask


def pad_responses(responses: Sequence[Sequence[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-padded ``(ids [B, R], mask [B, R])``, ``R`` >= 1."""
    width = max(1, max(len(r) for r in responses))
    ids = torch.full((len(responses), width), pad, dtype=torch.long)
    mask = torch.zeros((len(responses), width), dtype=torch.long)
    for i, r in enumerate(responses):
        ids[i, : len(r)] = torch.as_tensor(list(r), dtype=torch.long)
        mask[i, : len(r)] = 1
    return ids, mask


def response_budget(tokenizer, futures: Iterable, max_new_tokens: int, where: str, targets: Iterable[str] = ()) -> dict:
    """Warn at start-up when ``max_new_tokens`` cannot hold the task's answer for this tokenizer.

    Measured with the actual tokenizer: the longest ground-truth answer in the answer format
    (``format_answer(future)`` + EOS; below it no response can ever be a valid answer) and the
    longest of ``targets`` (SFT targets: reasoning + answer, what the SFT policy imitates; Qwen2.5
    reads every digit as a token, so a driving target is about 100 tokens). Returns both lengths."""

    def longest(texts) -> int:
        return max((len(tokenizer.encode(t, add_special_tokens=False)) + 1 for t in texts), default=0)

    out = {"answer_tokens": longest(format_answer(f) for f in futures), "target_tokens": longest(targets)}
    if out["answer_tokens"] > max_new_tokens:
        warnings.warn(
            f"{where}: max_response_tokens={max_new_tokens} cannot hold a valid answer: the longest "
            f"ground-truth answer takes {out['answer_tokens']} tokens with this tokenizer (<answer>..."
            f"</answer> + EOS); every response it cuts scores 0. Raise it to at least "
            f"{max(out['answer_tokens'], out['target_tokens'])}.",
            RuntimeWarning,
            stacklevel=2,
        )
    elif out["target_tokens"] > max_new_tokens:
        warnings.warn(
            f"{where}: max_response_tokens={max_new_tokens} is shorter than the longest SFT target "
            f"({out['target_tokens']} tokens with this tokenizer): responses in the trained format "
            "are cut before their answer closes.",
            RuntimeWarning,
            stacklevel=2,
        )
    return out


def teacher_forced_batch(
    processor,
    messages: Sequence[Sequence[dict]],
    responses: Sequence[Sequence[int]],
    pad_id: int | None = None,
    forbidden: Sequence[Sequence[str]] | None = None,
    privileged: bool = False,
) -> dict:
    """Prompt + response batch for a forward pass: model inputs plus ``response_ids [B, R]``,
    ``response_mask [B, R]`` and ``prompt_len`` (the column of the first response token).
    The prompts are student inputs under the leak guard unless ``privileged`` (the teacher's c^T)."""
    if len(messages) != len(responses):
        raise ValueError(f"teacher_forced_batch: {len(messages)} prompts but {len(responses)} responses")
    batch = _model_inputs(chat_inputs(processor, messages, forbidden=forbidden, privileged=privileged))
    return with_responses(batch, responses, processor.tokenizer.pad_token_id if pad_id is None else pad_id)


def with_responses(batch: dict, responses: Sequence[Sequence[int]], pad_id: int) -> dict:
    """A left-padded prompt batch (``chat_inputs``' model inputs) with ``responses`` appended:
    :func:`teacher_forced_batch`'s result."""
    if len(responses) != batch["input_ids"].shape[0]:
        raise ValueError(f"with_responses: {batch['input_ids'].shape[0]} prompts but {len(responses)} responses")
    resp, mask = pad_responses(responses, pad_id)
    out = dict(batch)
    out["input_ids"] = torch.cat([batch["input_ids"], resp], dim=1)
    out["attention_mask"] = torch.cat([batch["attention_mask"], mask], dim=1)
    if "mm_token_type_ids" in batch:  # response tokens are text tokens (type 0)
        out["mm_token_type_ids"] = torch.cat(
            [batch["mm_token_type_ids"], torch.zeros_like(resp, dtype=batch["mm_token_type_ids"].dtype)], dim=1
        )
    out["response_ids"], out["response_mask"] = resp, mask
    out["prompt_len"] = batch["input_ids"].shape[1]
    return out


def encode_prompts(
    processor, messages: Sequence[Sequence[dict]], forbidden: Sequence[Sequence[str]] | None, privileged: bool = False
) -> list[dict]:
    """Each student prompt's model inputs on its own (``chat_inputs`` of one, the leak guard
    included; ``privileged``: teacher contexts c^T, no guard): for a loop that reads the same prompts
    every epoch, encoded once."""
    guards = [None] * len(messages) if privileged else [[f] for f in forbidden]
    return [
        _model_inputs(chat_inputs(processor, [m], forbidden=g, privileged=privileged)) for m, g in zip(messages, guards)
    ]


def collate_prompts(encoded: Sequence[dict], pad_id: int) -> dict:
    """Encoded prompts (:func:`encode_prompts`) as one left-padded batch: what ``chat_inputs``
    gives for them together (pixels and grids in row order)."""
    width = max(e["input_ids"].shape[1] for e in encoded)

    def left_padded(key: str, fill: int) -> torch.Tensor:
        rows = [e[key] for e in encoded]
        return torch.cat([torch.nn.functional.pad(r, (width - r.shape[1], 0), value=fill) for r in rows])

    out = {"input_ids": left_padded("input_ids", pad_id), "attention_mask": left_padded("attention_mask", 0)}
    if "mm_token_type_ids" in encoded[0]:
        out["mm_token_type_ids"] = left_padded("mm_token_type_ids", 0)
    for key in ("pixel_values", "image_grid_thw"):
        if key in encoded[0]:
            out[key] = torch.cat([e[key] for e in encoded])
    return out


def response_logits(model, batch: dict) -> torch.Tensor:
    """Logits ``[B, R, V]`` that predict each response token (only those columns are
    materialised, via ``logits_to_keep``, so a 150k vocabulary over a 3k prompt never is; the
    last layer computes only those columns, :func:`last_layer_tail`; the rows' common text prefix
    runs once, :func:`prefix_shared_logits`; causal attention skips the keys no query sees,
    :func:`query_chunked_attention`; the patch embedding is a matmul, :func:`patch_embed_as_matmul`)."""
    width = batch["response_ids"].shape[1]
    device = next(model.parameters()).device
    inputs = {k: v.to(device) for k, v in _model_inputs(batch).items()}
    keep = width + 1
    prefix = common_prefix_length(inputs["input_ids"], inputs["attention_mask"], inputs.get("mm_token_type_ids"), keep)
    with query_chunked_attention(model), patch_embed_as_matmul(model), last_layer_tail(model, keep):
        # (gradient checkpointing turns the cache the shared prefix needs off)
        if prefix >= MIN_PREFIX and hasattr(model.model, "get_rope_index") and not is_checkpointing(model):
            logits = prefix_shared_logits(model, inputs, keep, prefix)
        else:
            logits = model(**inputs, logits_to_keep=keep, use_cache=False).logits
    return logits[:, :-1, :]


def token_logprobs(
    logits: torch.Tensor, ids: torch.Tensor, temperature: float = 1.0, banned_ids: Sequence[int] = ()
) -> torch.Tensor:
    """log pi(ids) under ``softmax(logits / temperature)`` with ``banned_ids`` at probability 0,
    ``[B, R]``: with the vision ids banned, exactly the distribution :func:`generate` samples."""
    scaled = logits.float() / temperature
    if len(banned_ids):
        scaled = scaled.index_fill(-1, torch.as_tensor(list(banned_ids), device=scaled.device), float("-inf"))
    picked = scaled.gather(-1, ids.to(logits.device).unsqueeze(-1)).squeeze(-1)
    return picked - torch.logsumexp(scaled, dim=-1)


def group_prompts(task, samples, group_size: int) -> tuple[list, list]:
    """``(messages, forbidden)``: each sample's student context c^S ``group_size`` times, with what the
    leak guard refuses in it (the markers and the sample's future as the hint writes it)."""
    messages, forbidden = [], []
    for s in samples:
        m = task.student_context(s)
        banned = forbidden_content(s.future)
        assert_no_leak(m, forbidden=banned)  # early; the rendered prompts are checked where they are built
        messages += [m] * group_size
        forbidden += [banned] * group_size
    return messages, forbidden
