"""Process-group, FSDP2 and Ray set-up shared by the workers."""

from __future__ import annotations

import os
import shutil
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


# Ray 2.x binds its GCS, raylet and worker gRPC servers to loopback only when the node address is
# 127.0.0.1, and picks that address only when its multi-node mode is off: this variable, read once
# when `ray` is first imported (ray/_private/ray_constants.py, ENABLE_RAY_CLUSTER). A passed
# `_node_ip_address="127.0.0.1"` is rewritten to the external address, and with it every server
# listens on all interfaces. Token authentication (on by default since Ray 2.59) stays as Ray ships it.
LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _worker_runtime_env() -> dict:
    """The Ray workers' environment: loopback process groups, and the driver's checkout on the path."""
    # Workers import the recipe from the same checkout as the driver, installed or not.
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    pythonpath = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    return {"env_vars": {"GLOO_SOCKET_IFNAME": "lo", "NCCL_SOCKET_IFNAME": "lo", "PYTHONPATH": pythonpath}}


def _start_private_cluster(ray, num_cpus: int, num_gpus: int | None, object_store_mb: int, runtime_env: dict) -> None:
    """Start this job's own single-node Ray (no dashboard, a short private temp dir)."""
    # RAY_ADDRESS (common on clusters) would make ray.init join that cluster, or refuse num_cpus:
    # the private cluster is what this job asked for (trainer.ray_address joins one)
    ignored = os.environ.pop("RAY_ADDRESS", None)
    if ignored:
        print(
            f"RAY_ADDRESS={ignored} ignored: this job starts its own private Ray cluster "
            "(trainer.ray_address=... joins a running one)",
            flush=True,
        )
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay short
    _PRIVATE_TEMP_DIRS.append(temp)
    ray.init(
        num_cpus=num_cpus,
        num_gpus=num_gpus,
        include_dashboard=False,
        _temp_dir=temp,
        object_store_memory=object_store_mb * 1024 * 1024,
        log_to_driver=True,
        runtime_env=runtime_env,
    )
    from ...signals import install_stop_handlers

    install_stop_handlers()  # Ray's core worker took SIGTERM over (its handler aborts the driver)


def init_ray(num_cpus: int, object_store_mb: int = 256, num_gpus: int | None = None, address: str = "") -> bool:
    """Ray for a job: a private single-node cluster (``address`` empty), else join ``address``.

    Returns True when this call started or joined Ray (the caller then shuts it down). An already
    initialised Ray must have room for ``num_cpus`` actors, or actors would wait forever.
    The private cluster listens on loopback only, with no dashboard, when this process had not
    imported ``ray`` before (docs/security.md, "Ray and security"); joining uses the cluster's token.
    ``num_gpus`` None lets Ray detect the GPUs.
    """
    import sys

    if not address and "ray" not in sys.modules:
        os.environ.setdefault(LOCAL_ONLY_ENV, "0")
    import ray

    if ray.is_initialized():
        have = ray.cluster_resources().get("CPU", 0)
        if have < num_cpus:
            raise RuntimeError(
                f"the running Ray cluster has {have:g} CPUs but this job needs {num_cpus} "
                "actor slots; call ray.shutdown() first or start Ray with more CPUs"
            )
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    runtime_env = _worker_runtime_env()
    if address:
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=True)
        return True
    _start_private_cluster(ray, num_cpus, num_gpus, object_store_mb, runtime_env)
    node_ip = ray.util.get_node_ip_address()
    if node_ip != "127.0.0.1":
        import warnings

        warnings.warn(
            f"Ray was imported before the recipe set {LOCAL_ONLY_ENV}=0, so its servers listen on "
            f"all interfaces of {node_ip}; its token authentication still refuses other clients",
            stacklevel=2,
        )
    return True


#: The temp dirs of the private clusters this process started (removed by :func:`shutdown_ray`).
_PRIVATE_TEMP_DIRS: list[str] = []


def shutdown_ray(wait_s: float = 15.0) -> None:
    """``ray.shutdown()`` and, for a private cluster, removal of its temp dir (sockets, logs, session
    files; Ray leaves it behind, world-writable), once its processes are gone: Ray's agents outlive
    ``ray.shutdown()`` by a second or so and would write into a dir removed before they end."""
    import time

    import ray

    ray.shutdown()
    while _PRIVATE_TEMP_DIRS:
        temp = _PRIVATE_TEMP_DIRS.pop()
        deadline = time.monotonic() + wait_s
        while _processes_using(temp) and time.monotonic() < deadline:
            time.sleep(0.2)
        shutil.rmtree(temp, ignore_errors=True)


def _processes_using(path: str) -> list[int]:
    """Live processes started with ``path`` on their command line (Linux /proc; elsewhere none)."""
    found = []
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if entry.isdigit() and entry != str(os.getpid()):
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    if path.encode() in f.read():
                        found.append(int(entry))
            except OSError:  # gone meanwhile
                pass
    return found


def place_roles(world_size: int, with_teacher: bool, gpu: bool, timeout_s: float = 120.0):
    """Ray options for the actor ranks and the teacher: ``(placement group, [actor opts], teacher opts)``.

    One placement-group bundle per actor rank, each with its own GPU on CUDA (NCCL needs a
    distinct device per rank). The teacher joins rank 0's bundle and shares its GPU, half each:
    requesting a GPU of its own would leave it unschedulable when every GPU holds a rank.
    Raises one clear error when the cluster cannot hold the bundles.
    """
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    bundles = [
        {"CPU": 2 if (with_teacher and rank == 0) else 1, **({"GPU": 1} if gpu else {})} for rank in range(world_size)
    ]
    group = placement_group(bundles, strategy="PACK")
    ready, _ = ray.wait([group.ready()], timeout=timeout_s)
    if not ready:
        remove_placement_group(group)
        need = f"{world_size} GPU(s)" if gpu else f"{sum(b['CPU'] for b in bundles)} CPUs"
        raise RuntimeError(
            f"trainer.world_size={world_size}{' + teacher' if with_teacher else ''} needs {need}; "
            f"the Ray cluster has {ray.cluster_resources()}"
        )

    def options(bundle: int, gpus: float) -> dict:
        strategy = PlacementGroupSchedulingStrategy(group, placement_group_bundle_index=bundle)
        return {"num_cpus": 1, "num_gpus": gpus if gpu else 0, "scheduling_strategy": strategy}

    shared = 0.5 if with_teacher else 1.0
    actors = [options(rank, shared if rank == 0 else 1.0) for rank in range(world_size)]
    return group, actors, (options(0, 0.5) if with_teacher else None)
