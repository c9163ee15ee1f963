"""A teacher-forced forward whose last decoder layer computes only what the kept logits read.

A forward that keeps the logits of its last ``keep`` columns (``logits_to_keep``: the response
tokens and the column before them) still runs every column through every layer. In the last
layer the earlier columns are read only through their keys and values, by the kept columns'
attention; their query projection, attention, output projection and MLP feed logits nobody
keeps. Inside :func:`last_layer_tail`, the last layer computes keys and values for every column
and the rest for the kept columns only: the same arithmetic on fewer columns, so logits and
gradients are the full forward's up to float rounding (``tests/engine/test_tail_queries.py``). On
the demo's SFT batch (8 rows, 274 prompt + 97 response columns, 4 layers) a forward and backward
take 18% less time (0.43 s -> 0.35 s on 2 CPUs, 2026-12-23), all of it in the last layer. Why not a library: transformers slices at the LM head only
(``logits_to_keep``), and nothing else in HF, TRL or verl trims the last layer.

The model runs unchanged: the last layer's ``forward`` is wrapped for the duration of the call
(the module, its parameters and their names stay as they are), its own code computes the kept
columns, and the earlier columns' keys and values reach its attention through the cache argument
it already takes (:class:`_PromptKeys`), projected and rotated by the layer's own modules and its
model's own ``apply_rotary_pos_emb``; a real cache (the keys and values of a prefix run before,
:mod:`.common_prefix`) gets the earlier columns' appended first. A model on an attention other
than SDPA, ``keep`` >= the columns, or gradient checkpointing (its backward recomputes the layer
after the block has ended, with the class's forward) runs as before. Only for forwards that read
the last ``keep`` columns' logits: never around generation.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager

import torch


class _PromptKeys:
    """The cache the last layer's attention updates: the earlier columns' keys and values, to
    which it appends the kept columns' own (``Cache.update``'s contract, for one layer, one call)."""

    def __init__(self, keys: torch.Tensor, values: torch.Tensor):
        self.keys, self.values = keys, values

    def update(self, keys, values, layer_idx, *args, **kwargs):
        return torch.cat([self.keys, keys], dim=-2), torch.cat([self.values, values], dim=-2)


def _text_model(model):
    inner = getattr(model, "model", model)
    return getattr(inner, "language_model", inner)


def _earlier_keys(layer, hidden: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> _PromptKeys:
    """Keys (rotated) and values of ``hidden``'s columns, as the layer's attention computes them."""
    attn = layer.self_attn
    rotate = sys.modules[type(attn).__module__].apply_rotary_pos_emb
    x = layer.input_layernorm(hidden)
    b, n, _ = x.shape
    keys = attn.k_proj(x).view(b, n, -1, attn.head_dim).transpose(1, 2)
    values = attn.v_proj(x).view(b, n, -1, attn.head_dim).transpose(1, 2)
    _, keys = rotate(keys, keys, cos, sin)
    return _PromptKeys(keys, values)


def _tail_mask(mask, start: int, width: int, past: int, device) -> torch.Tensor:
    """The kept rows of the layer's boolean attention mask ``[B, 1, L, past + L]``; when SDPA was
    left to its own causal mask (``None``: no padding), that causal mask's kept rows, written out."""
    if mask is not None:
        return mask[:, :, start:, :]
    cols = torch.arange(past + width, device=device)
    return (cols[None, :] <= torch.arange(past + start, past + width, device=device)[:, None])[None, None]


@contextmanager
def last_layer_tail(model, keep: int):
    """Within the block, the model's last text decoder layer computes queries, attention and MLP
    for the last ``keep`` columns only (keys and values for all): for a forward whose logits are
    read at those columns only. Its output at the earlier columns is its input, passed through."""
    text = _text_model(model)
    layer = text.layers[-1]
    if getattr(layer, "gradient_checkpointing", False) and layer.training:
        yield
        return
    wrapped = layer.forward

    def forward(hidden_states, attention_mask=None, position_ids=None, cache=None, **kwargs):
        width = hidden_states.shape[1]
        start = width - keep
        sdpa = text.config._attn_implementation == "sdpa"
        if not sdpa or start <= 0 or (attention_mask is not None and attention_mask.dtype != torch.bool):
            return wrapped(
                hidden_states, attention_mask=attention_mask, position_ids=position_ids, cache=cache, **kwargs
            )
        cos, sin = kwargs.pop("position_embeddings")
        head = hidden_states[:, :start]
        earlier = _earlier_keys(layer, head, cos[:, :start], sin[:, :start])
        past = 0
        if cache is not None:  # it holds the columns before these (a shared prefix): append, in order
            past = cache.get_seq_length(layer.self_attn.layer_idx)
            cache.update(earlier.keys, earlier.values, layer.self_attn.layer_idx)
            earlier = cache
        out = wrapped(
            hidden_states[:, start:],
            attention_mask=_tail_mask(attention_mask, start, width, past, hidden_states.device),
            position_ids=position_ids[..., start:] if position_ids is not None else None,
            cache=earlier,
            position_embeddings=(cos[:, start:], sin[:, start:]),
            **kwargs,
        )
        return torch.cat([head, out], dim=1)

    layer.forward = forward
    try:
        yield
    finally:
        del layer.forward  # the class's own forward again
