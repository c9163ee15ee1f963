"""The vision tower's patch embedding as the matrix product it is.

Qwen2-VL's patch embedding is a ``Conv3d`` whose kernel equals its stride, applied to inputs that
are each exactly one kernel (the processor's flattened patches): every output is one row of
patch values times the flattened kernel. On CPU the convolution (oneDNN) takes 6.2 ms forward
and backward for the demo SFT batch's 512 patches of 3x2x14x14, the same product as a matmul
1.4 ms (the module alone, medians of 30, 2026-12-23): 1.2% of a 0.38 s step. Same arithmetic, same
parameter (the convolution's own weight, viewed flat), so the outputs and gradients are the
convolution's up to float rounding (``tests/engine/test_patch_embed.py``).

The model runs unchanged: the module's ``forward`` is replaced for the block's duration only, and
a patch embedding of another shape (padding, dilation, a kernel that is not its stride) runs as before.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
import torch.nn.functional as F


def _flat_patch_embed(model):
    """The model's patch-embedding module when its convolution is one product per patch, else None."""
    inner = getattr(model, "model", model)
    embed = getattr(getattr(inner, "visual", None), "patch_embed", None)
    proj = getattr(embed, "proj", None)
    if not isinstance(proj, torch.nn.Conv3d):
        return None
    one_patch = tuple(proj.kernel_size) == tuple(proj.stride) and proj.groups == 1
    if not one_patch or any(proj.padding) or tuple(proj.dilation) != (1, 1, 1) or proj.padding_mode != "zeros":
        return None
    return embed


@contextmanager
def patch_embed_as_matmul(model):
    """Inside the block, the vision tower's patch embedding computes its convolution as a matmul."""
    embed = _flat_patch_embed(model)
    if embed is None:
        yield
        return
    proj = embed.proj

    def forward(hidden_states: torch.Tensor) -> torch.Tensor:
        weight = proj.weight  # [embed_dim, C, T, P, P]: each output row is a patch times this, flattened
        flat = hidden_states.to(weight.dtype).reshape(-1, weight[0].numel())
        return F.linear(flat, weight.reshape(weight.shape[0], -1), proj.bias)

    embed.forward = forward
    try:
        yield
    finally:
        del embed.forward  # the class's own forward again
