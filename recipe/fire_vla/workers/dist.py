"""Process-group, FSDP2 and Ray set-up shared by the workers (facts measured in DESIGN.md)."""

from __future__ import annotations

import os
import socket
import tempfile

import torch
import torch.distributed as dist


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("trainer.device=cuda but no CUDA device is visible")
    return name


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def init_process_group(rank: int, world_size: int, port: int, device: str) -> None:
    """gloo on CPU, nccl on GPU. Always initialised (also for one rank): fully_shard needs a mesh."""
    if dist.is_initialized():
        return
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    os.environ["MASTER_PORT"] = str(port)
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    backend = "nccl" if device == "cuda" else "gloo"
    if device == "cuda":
        torch.cuda.set_device(0)   # Ray gives each actor its own visible GPU
    dist.init_process_group(backend, rank=rank, world_size=world_size)


def shard_model(model, device: str, bf16: bool):
    """FSDP2: vision blocks, the vision tower, each decoder layer, then the root.

    The vision tower must be its own unit, or ``generate()`` mixes Tensors and DTensors.
    """
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    kwargs = {}
    if bf16:
        kwargs["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    visual = getattr(model, "visual", None) or getattr(model.model, "visual", None)
    language = getattr(model, "language_model", None) or getattr(model.model, "language_model", None)
    for block in visual.blocks:
        fully_shard(block, **kwargs)
    fully_shard(visual, **kwargs)
    for layer in language.layers:
        fully_shard(layer, **kwargs)
    fully_shard(model, **kwargs)
    return model


def init_ray(num_cpus: int, object_store_mb: int = 256) -> bool:
    """Local Ray with the settings that work on these machines (DESIGN.md).

    Returns True when this call started Ray (the caller then shuts it down). An already
    running Ray must have room for ``num_cpus`` actors, or actors would wait forever.
    """
    import ray

    if ray.is_initialized():
        have = ray.cluster_resources().get("CPU", 0)
        if have < num_cpus:
            raise RuntimeError(f"the running Ray cluster has {have:g} CPUs but this job needs {num_cpus} "
                               "actor slots; call ray.shutdown() first or start Ray with more CPUs")
        return False
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")   # Ray's socket paths must stay short
    # Workers import the recipe from the same checkout as the driver, installed or not.
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    pythonpath = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    ray.init(num_cpus=num_cpus, include_dashboard=False, _temp_dir=temp,
             object_store_memory=object_store_mb * 1024 * 1024, log_to_driver=True,
             runtime_env={"env_vars": {"GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1",
                                       "RAY_AUTH_MODE": "disabled", "PYTHONPATH": pythonpath}})
    return True
