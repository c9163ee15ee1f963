"""Process-group and FSDP2 set-up shared by the workers (Ray's: cluster.py)."""

from __future__ import annotations

import os
import tempfile

import torch
import torch.distributed as dist


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("trainer.device=cuda but no CUDA device is visible")
    return name


def rendezvous_file() -> str:
    """A fresh rendezvous path for one job's ranks, in a private (0700) directory.

    The ranks meet through torch's FileStore rather than a TCPStore: the TCPStore server listens
    on every interface and has no authentication. The ranks of a job share one node.
    """
    return os.path.join(tempfile.mkdtemp(prefix="fire-rdzv-"), "store")


def init_process_group(rank: int, world_size: int, rendezvous: str, device: str) -> None:
    """gloo on CPU, nccl on GPU, over loopback. Always initialised (also for one rank): fully_shard needs a mesh."""
    if dist.is_initialized():
        return
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    os.environ.setdefault("NCCL_SOCKET_IFNAME", "lo")
    backend = "nccl" if device == "cuda" else "gloo"
    if device == "cuda":
        torch.cuda.set_device(0)  # Ray gives each actor its own visible GPU
    store = dist.FileStore(rendezvous, world_size)
    dist.init_process_group(backend, store=store, rank=rank, world_size=world_size)


def shard_model(model, device: str, bf16: bool):
    """FSDP2: vision blocks, the vision tower, each decoder layer, then the root.

    The vision tower must be its own unit, or ``generate()`` mixes Tensors and DTensors. Under
    bf16 the blocks and layers compute in bf16, and the root (embeddings, final norm, lm_head:
    what no child unit holds) stays in fp32, so the logits, and with them the log-probs, the PPO
    ratio and PSD, are fp32: bf16 logits are off by up to 0.06 at |logit| 16-32. The root also
    holds tied embeddings (Qwen2.5-VL-3B), which a separate lm_head unit could not.
    """
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    kwargs, root = {}, {}
    if bf16:
        kwargs["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
        root["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.float32, reduce_dtype=torch.float32)
    visual = getattr(model, "visual", None) or getattr(model.model, "visual", None)
    language = getattr(model, "language_model", None) or getattr(model.model, "language_model", None)
    for block in visual.blocks:
        fully_shard(block, **kwargs)
    fully_shard(visual, **kwargs)
    for layer in language.layers:
        fully_shard(layer, **kwargs)
    fully_shard(model, **root)
    return model
