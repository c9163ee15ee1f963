"""Causal attention in query chunks: a teacher-forced forward skips the keys its queries cannot see.

With padding, a training forward's SDPA gets an explicit mask, and CPU SDPA then computes every
query against every key: the upper triangle that the causal mask zeroes is computed and thrown
away, forward and backward (even with ``is_causal`` the CPU kernel's backward barely skips it: 31
against 33 ms for the demo's shape, measured 2026-12-23). Here the queries run in chunks of at
least :data:`CHUNK` rows, each against the keys up to its own last row only: with 3 chunks the
work is 2/3 of the square. Every query still attends to exactly the keys it attended to (its mask
row, cut where it is all zeros), so outputs and gradients are SDPA's up to float rounding
(``tests/engine/test_causal_chunks.py``). On the demo's SFT step (8 rows, 335 queries over 371 keys
after the shared prefix, 4 layers, 2 CPUs) forward plus backward went from 0.398 s to 0.377 s
(alternated in one process, docs/results.md).
The key/value heads are read by their query heads in place (SDPA's ``enable_gqa`` on CPU) rather
than repeated per chunk. Why not a library: transformers hands SDPA one mask per layer, and
FlashAttention's causal kernels that skip the triangle run on GPUs only.

The model runs unchanged: its text attention is routed here by name (transformers'
``AttentionInterface``, as :mod:`..sampling.prefix_attention` does for decode steps) inside
:func:`query_chunked_attention` only; attention with fewer than two chunks' rows, non-causal
modules, soft-capping, or masks that are not ``[B, 1|H, rows, keys]`` go to SDPA's own function.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
import torch.nn.functional as F
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import repeat_kv, sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

from .model import is_checkpointing, routed_attention

NAME = "fire_causal_chunks_sdpa"
#: The fewest query rows a chunk has: below ~100 rows a chunk's kernel call costs more than the
#: keys it skips (2, 3 and 4 chunks of the demo's 335 rows: 5%, 7% and 6% off a step).
CHUNK = 100


def chunk_bounds(rows: int, chunk: int) -> list[int]:
    """Row boundaries ``[0, ..., rows]`` of ``rows // chunk`` near-equal chunks (at least one)."""
    n = max(1, rows // chunk)
    return [round(rows * i / n) for i in range(n + 1)]


def _chunk_mask(mask: torch.Tensor | None, start: int, stop: int, past: int, keys: int, device) -> torch.Tensor:
    """Rows ``start:stop`` of the attention mask over the first ``keys`` keys; when SDPA was left to
    its own causal mask (``None``), that mask's rows, written out (query ``i`` sees keys ``<= past + i``)."""
    if mask is not None:
        return mask[:, :, start:stop, :keys]
    cols = torch.arange(keys, device=device)
    return (cols[None, :] <= torch.arange(past + start, past + stop, device=device)[:, None])[None, None]


def attention(module, query, key, value, attention_mask, dropout=0.0, scaling=None, **kwargs):
    """The text attention inside :func:`query_chunked_attention`: ``[B, L, H, D]``, as SDPA's."""
    rows, keys = query.shape[2], key.shape[2]
    bounds = chunk_bounds(rows, CHUNK)
    plain = (
        len(bounds) < 3
        or not getattr(module, "is_causal", True)
        or kwargs.get("softcap") is not None
        or kwargs.get("position_bias") is not None
        or (attention_mask is not None and (attention_mask.dim() != 4 or attention_mask.shape[-2:] != (rows, keys)))
    )
    if plain:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
        )
    groups = query.shape[1] // key.shape[1]
    gqa = groups > 1 and query.device.type == "cpu"  # elsewhere a masked GQA call can fall back to math
    if groups > 1 and not gqa:
        key, value = repeat_kv(key, groups), repeat_kv(value, groups)
    past, parts = keys - rows, []
    for start, stop in zip(bounds, bounds[1:]):
        seen = past + stop  # the chunk's last query sees no key after its own column
        mask = _chunk_mask(attention_mask, start, stop, past, seen, query.device)
        parts.append(
            F.scaled_dot_product_attention(
                query[:, :, start:stop],
                key[:, :, :seen],
                value[:, :, :seen],
                attn_mask=mask,
                dropout_p=dropout,
                scale=scaling,
                enable_gqa=gqa,
            )
        )
    return torch.cat(parts, dim=2).transpose(1, 2).contiguous(), None


AttentionInterface.register(NAME, attention)
AttentionMaskInterface.register(NAME, sdpa_mask)


@contextmanager
def query_chunked_attention(model):
    """Inside the block, the model's SDPA text attention runs in causal query chunks (:func:`attention`).
    Other attentions, and gradient checkpointing (its backward recomputes the layers after the
    block has ended, and must see the same calls), run as before."""
    if model.config.get_text_config()._attn_implementation != "sdpa" or is_checkpointing(model):
        yield
        return
    with routed_attention(model, NAME):
        yield
