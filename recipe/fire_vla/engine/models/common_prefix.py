"""A teacher-forced forward that runs the rows' common text prefix once for the whole batch.

Every prompt of a chat model opens with the same turn (Qwen2.5-VL's template: the system prompt
and the user turn's opening, 57 of the ~369 tokens of a demo SFT row). A forward over a batch
computes those columns once per row; here they run once, as a batch of one, and every row's
remaining columns attend to that one copy of their keys and values (the cache argument the model
already takes, repeated per row; gradients flow back through it and sum over the rows). The same
arithmetic: logits and gradients equal the full forward's up to float rounding
(``tests/engine/test_common_prefix.py``).

Left padding sits before the prefix, so each row's padding block moves to just after the prefix:
masked columns are invisible wherever they are, and the 3D rotary positions are the model's own
(``get_rope_index``, which numbers a row's unmasked tokens in order), computed once for the whole
rearranged batch. The response columns stay last, so ``logits_to_keep`` still reads them. Why not
a library: transformers and TRL forward each row whole (TRL's packing removes padding, not
repeats), and vLLM's prefix caching serves inference only.
"""

from __future__ import annotations

import torch

from .tail_queries import cache_argument

#: Below this many shared tokens the second model call costs more than it saves.
MIN_PREFIX = 8


def common_prefix_length(input_ids: torch.Tensor, attention_mask: torch.Tensor, mm_token_type_ids, keep: int) -> int:
    """Tokens every row starts with after its left padding, text only (an image placeholder's
    embedding is its own row's image), before the last ``keep`` columns (those the logits read)."""
    starts = (attention_mask == 0).long().cumprod(dim=1).sum(dim=1)  # left padding per row
    rows = input_ids.shape[0]
    limit = int((input_ids.shape[1] - keep - starts).min())
    cols = torch.arange(max(limit, 0), device=input_ids.device)
    if len(cols) == 0 or rows < 2:
        return 0
    at = starts[:, None] + cols[None, :]
    ids = input_ids.gather(1, at)
    same = (ids == ids[:1]).all(dim=0)
    if mm_token_type_ids is not None:
        same &= (mm_token_type_ids.gather(1, at) == 0).all(dim=0)
    different = (~same).nonzero()
    return int(different[0]) if len(different) else len(cols)


def _prefix_first(tensor: torch.Tensor, starts: torch.Tensor, prefix: int) -> torch.Tensor:
    """Each row with its left padding moved to just after its first ``prefix`` real columns."""
    cols = torch.arange(tensor.shape[1], device=tensor.device)[None, :]
    s = starts[:, None]
    source = torch.where(cols < prefix, cols + s, torch.where(cols < prefix + s, cols - prefix, cols))
    return tensor.gather(1, source)


def prefix_shared_logits(model, inputs: dict, keep: int, prefix: int) -> torch.Tensor:
    """Logits of the last ``keep`` columns of ``inputs`` (left-padded prompts + responses: a
    :func:`teacher_forced_batch`'s model inputs), with the first ``prefix`` tokens after each row's
    padding (:func:`common_prefix_length`) run once."""
    mask = inputs["attention_mask"]
    starts = (mask == 0).long().cumprod(dim=1).sum(dim=1)
    ids, mask = _prefix_first(inputs["input_ids"], starts, prefix), _prefix_first(mask, starts, prefix)
    types = _prefix_first(inputs["mm_token_type_ids"], starts, prefix)
    positions, _ = model.model.get_rope_index(
        ids, mm_token_type_ids=types, image_grid_thw=inputs.get("image_grid_thw"), attention_mask=mask
    )
    name = cache_argument(model)  # `cache`, or `past_key_values` before transformers 5.2x
    head = model.model(
        input_ids=ids[:1, :prefix],
        attention_mask=mask[:1, :prefix],
        position_ids=positions[:, :1, :prefix],
        use_cache=True,
    )
    cache = head.cache if name == "cache" else head.past_key_values
    cache.batch_repeat_interleave(ids.shape[0])
    out = model(
        input_ids=ids[:, prefix:],
        attention_mask=mask,
        position_ids=positions[:, :, prefix:],
        mm_token_type_ids=types[:, prefix:],
        pixel_values=inputs.get("pixel_values"),
        image_grid_thw=inputs.get("image_grid_thw"),
        use_cache=True,
        logits_to_keep=keep,
        **{name: cache},
    )
    return out.logits
