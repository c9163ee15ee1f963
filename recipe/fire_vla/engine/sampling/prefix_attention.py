"""Decode attention over a shared prompt: a group's G rows read one copy of its prompt's keys and values.

A decode step's attention reads every row's keys and values. With the prompt's cache gathered to
one copy per row, each prompt's keys and values are read G times a step: on the demo (32 rows,
269 prompt + up to 128 response columns, 4 layers, fp32) 26 MB a step, 2.5x the weights, and the
CPU's SDPA kernel is bound by that memory traffic (2.9 ms of a 7.6 ms step, measured 2026-12-18).
Here the prompt's keys and values stay one copy per distinct prompt, each row's own response
keys and values go to a buffer of its own, and each step attends to both parts and merges them
exactly: softmax over the concatenation = the two partial softmaxes rescaled by their maxima and
sums (the log-sum-exp merge of split attention, as in cascade attention).

The model runs unchanged: its text attention is routed here by name (transformers'
``AttentionInterface``; the text config's ``_attn_implementation`` is switched for the decode steps
only, and never saved) and every forward that is not a decode step of :class:`DecodeState` is
SDPA's own, exactly as before. Why not a library: HF's ``generate`` repeats the prompt per sample
(shared_prompt.py), and vLLM's own prefix caching needs vLLM (``rollout.backend=vllm``).
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import torch
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

from ..models.model import routed_attention

NAME = "fire_shared_prefix_sdpa"
_ACTIVE: ContextVar[DecodeState | None] = ContextVar("fire_decode_state", default=None)


def attention_with_lse(query, key, value, scale: float, bias=None):
    """Softmax attention ``[N, H, L, D]`` and each query's log-sum-exp ``[N, H, L]``: what merging
    two parts of one softmax exactly needs (the public ``scaled_dot_product_attention`` returns no
    log-sum-exp). On CPU it is SDPA's own kernel; on other devices :func:`_written_out`."""
    if query.device.type != "cpu":
        return _written_out(query, key, value, scale, bias)
    return torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(query, key, value, attn_mask=bias, scale=scale)


def _written_out(query, key, value, scale: float, bias=None):
    """The same arithmetic in public ops (a CPU-only kernel has no CUDA twin to call)."""
    scores = torch.matmul(query, key.transpose(-1, -2)) * scale
    if bias is not None:
        scores = scores + bias
    return torch.matmul(torch.softmax(scores, -1), value), torch.logsumexp(scores, -1)


@dataclass
class DecodeState:
    """Everything a decode step attends to, per layer: the distinct prompts' keys and values
    ``[P, KV, Lp, D]`` with their padding as an additive bias ``[P, 1, 1, Lp]``, each prompt read by
    ``rows_per_prompt`` consecutive rows, and the rows' response keys and values ``[B, KV, N, D]``
    (``filled`` columns so far)."""

    prompt_keys: list
    prompt_values: list
    prompt_bias: torch.Tensor
    rows_per_prompt: int
    response_keys: list
    response_values: list
    filled: int = 0

    @classmethod
    def start(cls, cache, attention_mask: torch.Tensor, index: torch.Tensor, max_new_tokens: int) -> DecodeState:
        """From the distinct prompts' cache (one forward over them) and ``index`` (row -> prompt).
        Rows that do not split evenly into consecutive runs of one prompt get a prompt copy each."""
        keys = [layer.keys for layer in cache.layers]
        values = [layer.values for layer in cache.layers]
        bias = torch.zeros(attention_mask.shape, dtype=keys[0].dtype, device=keys[0].device)
        bias = bias.masked_fill(attention_mask == 0, float("-inf"))[:, None, None, :]
        prompts, rows = attention_mask.shape[0], len(index)
        r = rows // prompts if rows % prompts == 0 else 0
        index = index.to(keys[0].device)
        if not r or not torch.equal(index, torch.arange(prompts, device=index.device).repeat_interleave(r)):
            keys, values = [k.index_select(0, index) for k in keys], [v.index_select(0, index) for v in values]
            bias, r = bias.index_select(0, index), 1
        columns = max(1, max_new_tokens)
        return cls(
            keys,
            values,
            bias,
            r,
            [k.new_empty(rows, k.shape[1], columns, k.shape[3]) for k in keys],
            [v.new_empty(rows, v.shape[1], columns, v.shape[3]) for v in values],
        )

    def keep(self, rows: torch.Tensor) -> None:
        """Only ``rows`` go on (finished rows leave); their prompts become one copy per row."""
        prompts = rows // self.rows_per_prompt
        self.prompt_keys = [k.index_select(0, prompts) for k in self.prompt_keys]
        self.prompt_values = [v.index_select(0, prompts) for v in self.prompt_values]
        self.prompt_bias, self.rows_per_prompt = self.prompt_bias.index_select(0, prompts), 1
        self.response_keys = [k.index_select(0, rows) for k in self.response_keys]
        self.response_values = [v.index_select(0, rows) for v in self.response_values]

    def attend(
        self, layer: int, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, scaling: float
    ) -> torch.Tensor:
        """One decode step of layer ``layer`` as SDPA's forward takes it: ``query [B, H, 1, D]``, the
        new token's ``key`` and ``value [B, KV, 1, D]``; returns ``[B, 1, H, D]``."""
        rows, heads, _, dim = query.shape
        out = self.attend_rows(layer, query[:, :, 0], key[:, :, 0], value[:, :, 0], scaling)
        return out.view(rows, 1, heads, dim)

    def attend_rows(
        self, layer: int, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, scaling: float
    ) -> torch.Tensor:
        """One decode step of layer ``layer``: ``query [B, H, D]``, the new token's ``key`` and
        ``value [B, KV, D]`` (stored as column ``filled``); returns ``[B, H * D]``."""
        rows, heads, dim = query.shape
        kv = key.shape[1]
        g, r = heads // kv, self.rows_per_prompt
        prompts = rows // r
        t = self.filled
        self.response_keys[layer][:, :, t] = key
        self.response_values[layer][:, :, t] = value
        own_k, own_v = self.response_keys[layer][:, :, : t + 1], self.response_values[layer][:, :, : t + 1]
        q = query.reshape(rows, kv, g, dim)  # head h reads key/value head h // g
        # the prompt part: all r rows x g heads of a prompt against its one copy
        qp = q.view(prompts, r, kv, g, dim).transpose(1, 2).reshape(prompts, kv, r * g, dim)
        op, lp = attention_with_lse(qp, self.prompt_keys[layer], self.prompt_values[layer], scaling, self.prompt_bias)
        op = op.view(prompts, kv, r, g, dim).transpose(1, 2).reshape(rows, kv, g, dim)
        lp = lp.view(prompts, kv, r, g).transpose(1, 2).reshape(rows, kv, g)
        # the response part: each row against its own columns (all of them, so no mask)
        orr, lr = attention_with_lse(q, own_k, own_v, scaling)
        # softmax over both parts = each part's output weighted by its share of the total mass
        out = torch.lerp(orr, op, torch.sigmoid(lp - lr).unsqueeze(-1))
        return out.reshape(rows, heads * dim)


def attention(module, query, key, value, attention_mask, scaling=None, **kwargs):
    """The text attention while :func:`decoding` is active; SDPA's own otherwise."""
    state = _ACTIVE.get()
    if state is None or query.shape[2] != 1:
        return sdpa_attention_forward(module, query, key, value, attention_mask, scaling=scaling, **kwargs)
    return state.attend(
        module.layer_idx, query, key, value, scaling if scaling is not None else query.shape[-1] ** -0.5
    ), None


AttentionInterface.register(NAME, attention)
AttentionMaskInterface.register(NAME, sdpa_mask)


@contextmanager
def decoding(model, state: DecodeState):
    """Route the model's text attention through ``state`` (decode steps) inside the block."""
    running = model.config.get_text_config()._attn_implementation
    if running != "sdpa":
        raise ValueError(f"shared-prefix decoding extends SDPA attention; the model runs {running!r}")
    with routed_attention(model, NAME):
        token = _ACTIVE.set(state)
        try:
            yield state
        finally:
            _ACTIVE.reset(token)


def decode_step(model, state: DecodeState, ids: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """Logits ``[B, V]`` after feeding one token per row (``ids [B, 1]``) at ``positions``."""
    with decoding(model, state):
        logits = model(input_ids=ids, position_ids=positions, use_cache=False).logits[:, -1]
    state.filled += 1
    return logits
