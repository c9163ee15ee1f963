"""One forward per distinct prompt: a group's G responses read one copy of its keys and values.

GRPO samples G responses per prompt, and the update and the teacher score every one of them, so
each sequence is that prompt (image tokens + ego history: ~270 of its ~370 tokens in the demo)
plus a response. Here the prompt runs once, with a KV cache; the cache rows are then gathered
(``Cache.reorder_cache``, an ``index_select``) to one per response, and the responses continue
from it. Causal attention makes this exact: no prompt position sees a response token. Gradients
flow back through the gather, so the update's loss reaches the prompt positions once per response,
as with the full sequences.

HF's ``generate`` cannot prefill a prompt once for G samples (it repeats the inputs G times before
its first forward), which is why :func:`sample` is a sampling loop of its own (measured on the demo
model: the 32-row prefill takes 0.31 s, the 8 distinct prompts' 0.065 s, of a 1.25 s rollout).

Positions: a Qwen2.5-VL prompt gets its 3D rotary positions from the model's own
``get_rope_index`` (left padding included); each continuation token then sits one text position
after the previous, all three components equal, as the model itself continues a cached sequence.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import torch
import torch.distributed as dist


def distinct_prompts(messages: Sequence) -> tuple[list, torch.Tensor]:
    """``(prompts, index)``: runs of equal consecutive message lists collapse to one prompt
    (a group's G copies), and row ``i`` reads prompt ``index[i]``."""
    prompts, index = [], []
    for m in messages:
        if not prompts or not (m is prompts[-1] or m == prompts[-1]):
            prompts.append(m)
        index.append(len(prompts) - 1)
    return prompts, torch.tensor(index, dtype=torch.long)


def merged_forbidden(forbidden: Sequence[Sequence[str]] | None, index: torch.Tensor) -> list[tuple] | None:
    """Per distinct prompt, everything its rows forbid (the leak guard checks each prompt once)."""
    if forbidden is None:
        return None
    merged: list[list[str]] = [[] for _ in range(int(index.max()) + 1 if len(index) else 0)]
    for row, prompt in enumerate(index.tolist()):
        merged[prompt] += [f for f in forbidden[row] if f not in merged[prompt]]
    return [tuple(f) for f in merged]


def _cache_kwarg(model) -> str:
    """transformers 5.27 renamed the forward's ``past_key_values`` to ``cache``."""
    return "cache" if "cache" in inspect.signature(type(model).forward).parameters else "past_key_values"


def _output_cache(output):
    cache = getattr(output, "cache", None)
    return cache if cache is not None else output.past_key_values


def prompt_positions(model, inputs: dict) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """``(position_ids, next_position [b, 1], mrope)`` of a left-padded prompt batch.

    Image prompts on a Qwen2.5-VL model: the model's ``get_rope_index`` (3D, ``[3, b, P]``), and
    the first text position after the prompt is its attended length + delta. Otherwise 1D positions counted
    over the attended tokens, so left padding shifts nothing."""
    mask = inputs["attention_mask"]
    core = getattr(model, "model", model)
    if "image_grid_thw" in inputs and hasattr(core, "get_rope_index"):
        params = inspect.signature(core.get_rope_index).parameters
        extra = {k: inputs[k] for k in ("mm_token_type_ids",) if k in params and k in inputs}
        positions, delta = core.get_rope_index(
            inputs["input_ids"], image_grid_thw=inputs["image_grid_thw"], attention_mask=mask, **extra
        )
        # delta is relative to the attended (unpadded) length: text continues at that length + delta
        attended = mask.long().sum(dim=-1, keepdim=True)
        return positions, attended + delta.reshape(-1, 1).to(mask.device), True
    positions = (mask.long().cumsum(-1) - 1).clamp_min(0)
    return positions, positions.max(dim=-1, keepdim=True).values + 1, False


@dataclass
class Prefix:
    """Prompt state, one row per response: the cache, the mask so far, where text continues."""

    cache: object
    attention_mask: torch.Tensor  # [B, columns so far]
    next_position: torch.Tensor  # [B, 1] text position of the next token
    mrope: bool
    last_logits: torch.Tensor  # [B, V] the prompt's last column: predicts the first response token
    cache_kwarg: str  # the forward's name for the cache


def prefill(model, inputs: dict, index: torch.Tensor) -> Prefix:
    """Run the distinct prompts once and gather their state to the rows of ``index``."""
    positions, next_position, mrope = prompt_positions(model, inputs)
    index = index.to(inputs["input_ids"].device)
    out = model(**inputs, position_ids=positions, use_cache=True, logits_to_keep=1)
    cache = _output_cache(out)
    cache.reorder_cache(index)
    return Prefix(
        cache,
        inputs["attention_mask"].index_select(0, index),
        next_position.index_select(0, index),
        mrope,
        out.logits[:, -1].index_select(0, index),
        _cache_kwarg(model),
    )


def extend(model, prefix: Prefix, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Feed ``ids [B, L]`` (``mask`` 0 at padding) after the prefix; returns their logits ``[B, L, V]``
    and advances the prefix (cache, mask, positions)."""
    steps = torch.arange(ids.shape[1], device=ids.device)
    positions = prefix.next_position.to(ids.device) + steps  # [B, L]
    if prefix.mrope:
        positions = positions.unsqueeze(0).expand(3, -1, -1)
    prefix.attention_mask = torch.cat([prefix.attention_mask, mask.to(prefix.attention_mask.dtype)], dim=1)
    out = model(
        input_ids=ids,
        attention_mask=prefix.attention_mask,
        position_ids=positions,
        use_cache=True,
        **{prefix.cache_kwarg: prefix.cache},
    )
    prefix.next_position = prefix.next_position + ids.shape[1]
    return out.logits


def continuation_logits(
    model, inputs: dict, index: torch.Tensor, responses: torch.Tensor, response_mask: torch.Tensor
) -> torch.Tensor:
    """Logits ``[B, R, V]`` predicting each response token: column 0 from the prompt's last
    position, column j from response token j - 1 (what a full-sequence forward gives)."""
    prefix = prefill(model, inputs, index)
    first = prefix.last_logits.unsqueeze(1)
    if responses.shape[1] == 1:
        return first
    rest = extend(model, prefix, responses[:, :-1], response_mask[:, :-1])
    return torch.cat([first, rest], dim=1)


def pick_tokens(
    logits: torch.Tensor, temperature: float, top_p: float, banned: torch.Tensor | None, generator: torch.Generator
) -> torch.Tensor:
    """One token per row from ``logits [B, V]``: greedy at temperature 0, else a draw from the
    tempered softmax without ``banned`` ids, restricted to the top-p nucleus (HF's TopPLogitsWarper:
    the smallest set whose probability reaches ``top_p``; 1.0 = all)."""
    scaled = logits.float()
    if banned is not None and banned.numel():
        scaled = scaled.index_fill(-1, banned, float("-inf"))
    if temperature <= 0:
        return scaled.argmax(dim=-1)
    scaled = scaled / temperature
    if top_p < 1.0:
        ordered, order = torch.sort(scaled, descending=False, dim=-1)
        cumulative = ordered.softmax(dim=-1).cumsum(dim=-1)
        drop = cumulative <= 1 - top_p
        drop[..., -1] = False  # keep at least the most likely token
        scaled = scaled.masked_fill(drop.scatter(-1, order, drop), float("-inf"))
    return torch.multinomial(scaled.softmax(dim=-1), 1, generator=generator).squeeze(-1)


def _everyone_finished(finished: torch.Tensor, synced: bool) -> bool:
    """With ``synced`` (FSDP ranks), True only once every rank's rows have finished: a rank that
    stopped early would leave the others waiting in their all-gathers."""
    left = (~finished).sum().reshape(1).to(torch.int64)
    if synced:
        dist.all_reduce(left)
    return int(left) == 0


def _prefill_rows(model, inputs: dict, index: torch.Tensor, max_new_tokens: int):
    """The distinct prompts' one forward, as ``(decode state, first logits [B, V], next text
    position [B, 1], mrope)`` with one row per row of ``index``."""
    from .prefix_attention import DecodeState

    positions, next_position, mrope = prompt_positions(model, inputs)
    out = model(**inputs, position_ids=positions, use_cache=True, logits_to_keep=1)
    index = index.to(inputs["input_ids"].device)
    state = DecodeState.start(_output_cache(out), inputs["attention_mask"], index, max_new_tokens)
    return state, out.logits[:, -1].index_select(0, index), next_position.index_select(0, index), mrope


def _until_eos(tokens: torch.Tensor, steps: int, rows: int, max_new_tokens: int, eos_ids: Sequence[int]) -> list:
    """Each row of ``tokens``' first ``steps`` columns, up to and including its first EOS."""
    eos_set = set(int(e) for e in eos_ids)
    responses = []
    for row in tokens[:, :steps].tolist() if max_new_tokens else [[] for _ in range(rows)]:
        ids = []
        for t in row:
            ids.append(t)
            if t in eos_set:
                break
        responses.append(ids)
    return responses


@torch.no_grad()
def sample(
    model,
    inputs: dict,
    index: torch.Tensor,
    *,
    temperature: float,
    top_p: float,
    max_new_tokens: int,
    eos_ids: Sequence[int],
    pad_id: int | None,
    banned_ids: Sequence[int] = (),
    seed: int = 0,
    synced_gpus: bool = False,
) -> list[list[int]]:
    """Sampled responses, one per row of ``index``, up to and including the first EOS.

    The prompts run once; decode steps read each prompt's keys and values once for its rows
    (:mod:`.prefix_attention`). Rows that have finished leave the batch once they are half of it
    (demo answers end between ~90 and 128 tokens); each row still draws from its own softmax,
    though which random numbers it gets depends on the rows beside it."""
    from .decode_step import FusedDecoder
    from .prefix_attention import decode_step

    fused = FusedDecoder.of(model)
    step_fn = fused.step if fused is not None else partial(decode_step, model)
    device = inputs["input_ids"].device
    state, logits, next_position, mrope = _prefill_rows(model, inputs, index, max_new_tokens)
    generator = torch.Generator(device=device).manual_seed(int(seed))
    banned = torch.tensor(list(banned_ids), dtype=torch.long, device=device) if banned_ids else None
    eos = torch.tensor(list(eos_ids), dtype=torch.long, device=device)
    pad = pad_id if pad_id is not None else int(eos_ids[0])  # fills rows that have finished
    rows = len(index)
    tokens = torch.full((rows, max(1, max_new_tokens)), pad, dtype=torch.long, device=device)
    active = torch.arange(rows, device=device)  # the batch's rows, as rows of `tokens`
    finished = torch.zeros(rows, dtype=torch.bool, device=device)
    steps = 0
    for step in range(max_new_tokens):
        token = pick_tokens(logits, temperature, top_p, banned, generator)
        token = torch.where(finished, torch.full_like(token, pad), token)
        tokens[active, step] = token
        steps = step + 1
        finished |= torch.isin(token, eos)
        if step + 1 == max_new_tokens or _everyone_finished(finished, synced_gpus):
            break
        done = int(finished.sum())
        # half the rows finished: drop them; a synced rank whose rows all finished keeps one stepping
        if (2 * done >= len(active) and done < len(active)) or (synced_gpus and done == len(active) > 1):
            keep = (~finished).nonzero().flatten() if done < len(active) else active.new_zeros(1)
            state.keep(keep)
            active, finished, token, next_position = active[keep], finished[keep], token[keep], next_position[keep]
        step_positions = next_position.unsqueeze(0).expand(3, -1, -1) if mrope else next_position
        logits = step_fn(state, token[:, None], step_positions)
        next_position = next_position + 1
    return _until_eos(tokens, steps, rows, max_new_tokens, eos_ids)
