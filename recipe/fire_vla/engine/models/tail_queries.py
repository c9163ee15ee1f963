"""A teacher-forced forward whose last decoder layer computes only what the kept logits read.

A forward that keeps the logits of its last ``keep`` columns (``logits_to_keep``: the response
tokens and the column before them) still runs every column through every layer. In the last
layer the earlier columns are read only through their keys and values, by the kept columns'
attention; their query projection, attention, output projection and MLP feed logits nobody
keeps. Inside :func:`last_layer_tail`, the last layer computes keys and values for every column
and the rest for the kept columns only: the same arithmetic on fewer columns, so logits and
gradients are the full forward's up to float rounding (``tests/engine/test_tail_queries.py``). On
the demo's SFT batch (8 rows, 274 prompt + 97 response columns, 4 layers) a forward and backward
take 18% less time (0.43 s -> 0.35 s on 2 CPUs, 2026-12-23), all of it in the last layer. Why not a
library: transformers slices at the LM head only (``logits_to_keep``), and nothing else in HF, TRL
or verl trims the last layer.

The model runs unchanged: the last layer's ``forward`` is wrapped for the duration of the call
(the module, its parameters and their names stay as they are) and its own code computes the kept
columns. The earlier columns' keys and values come from the layer's own attention, called on them
and stopped where it hands its keys and values to its cache (:class:`_Capture`: the projections and
rotary embedding of whatever transformers version runs; their queries are computed and dropped),
and reach the kept columns' attention through the cache argument it already takes
(:class:`_PromptKeys`); a real cache (the keys and values of a prefix run before,
:mod:`.common_prefix`) gets them appended first. A model on an attention other than SDPA, ``keep``
>= the columns, or gradient checkpointing (its backward recomputes the layer after the block has
ended, with the class's forward) runs as before. Only for forwards that read the last ``keep``
columns' logits: never around generation.
"""

from __future__ import annotations

import inspect
from contextlib import contextmanager

import torch

from .causal_chunks import NAME as CHUNKED
from .model import is_checkpointing


class _PromptKeys:
    """The cache the last layer's attention updates: the earlier columns' keys and values, to
    which it appends the kept columns' own (``Cache.update``'s contract, for one layer, one call)."""

    def __init__(self, keys: torch.Tensor, values: torch.Tensor):
        self.keys, self.values = keys, values

    def update(self, keys, values, layer_idx, *args, **kwargs):
        return torch.cat([self.keys, keys], dim=-2), torch.cat([self.values, values], dim=-2)


class _Captured(Exception):
    """Raised by :class:`_Capture` to stop the attention once it has its keys and values."""


class _Capture:
    """A cache that takes the keys and values the attention hands it and stops the call: the
    layer's own projections and rotary embedding, whatever the transformers version names them."""

    def update(self, keys, values, layer_idx, *args, **kwargs):
        self.keys, self.values = keys, values
        raise _Captured


def _text_model(model):
    inner = getattr(model, "model", model)
    return getattr(inner, "language_model", inner)


def cache_argument(module) -> str:
    """The name ``module.forward`` takes its cache under: ``cache`` (transformers >= 5.2x) or
    ``past_key_values`` (earlier; the engines venv's 5.10)."""
    return "cache" if "cache" in inspect.signature(type(module).forward).parameters else "past_key_values"


def _columns(tensor, start: int, stop: int | None = None):
    """Columns ``start:stop`` of a rotary table: its sequence axis is the second from last in every
    layout (``[B, L, D]``, and Qwen's 3D ``[3, B, L, D]``)."""
    return tensor[..., start:stop, :]


def _earlier_keys(layer, hidden: torch.Tensor, position_embeddings, name: str) -> _PromptKeys:
    """Keys (rotated) and values of ``hidden``'s columns, computed by the layer's attention itself."""
    capture = _Capture()
    try:
        layer.self_attn(
            hidden_states=layer.input_layernorm(hidden),
            attention_mask=None,
            position_embeddings=position_embeddings,
            **{name: capture},
        )
    except _Captured:
        return _PromptKeys(capture.keys, capture.values)
    raise RuntimeError(f"{type(layer.self_attn).__name__} did not hand its keys to the cache it was given")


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
    if is_checkpointing(model) and layer.training:
        yield
        return
    wrapped, name = layer.forward, cache_argument(layer)

    def forward(hidden_states, *args, **kwargs):
        width, mask = hidden_states.shape[1], kwargs.get("attention_mask")
        start = width - keep
        sdpa = text.config._attn_implementation in ("sdpa", CHUNKED)  # SDPA, or SDPA in query chunks
        if args or not sdpa or start <= 0 or (mask is not None and mask.dtype != torch.bool):
            return wrapped(hidden_states, *args, **kwargs)
        cos, sin = kwargs["position_embeddings"]
        head = hidden_states[:, :start]
        earlier, cache = (
            _earlier_keys(layer, head, (_columns(cos, 0, start), _columns(sin, 0, start)), name),
            kwargs.get(name),
        )
        past = 0
        if cache is not None:  # it holds the columns before these (a shared prefix): append, in order
            past = cache.get_seq_length(layer.self_attn.layer_idx)
            cache.update(earlier.keys, earlier.values, layer.self_attn.layer_idx)
            earlier = cache
        tail = dict(kwargs, attention_mask=_tail_mask(mask, start, width, past, hidden_states.device))
        tail["position_embeddings"] = (_columns(cos, start), _columns(sin, start))
        tail[name] = earlier
        for key in ("position_ids", "cache_position"):
            if tail.get(key) is not None:
                tail[key] = tail[key][..., start:]
        return torch.cat([head, wrapped(hidden_states[:, start:], **tail)], dim=1)

    layer.forward = forward
    try:
        yield
    finally:
        del layer.forward  # the class's own forward again
