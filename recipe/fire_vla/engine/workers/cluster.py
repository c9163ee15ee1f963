"""Ray for a job: its private single-node cluster (or a joined one), started first, and the
placement of its roles.

An RL job starts Ray before it imports the engine (:func:`job_cluster`, from the entry): Ray then
starts one worker process per role, and each imports the engine (torch, transformers, the workers'
modules: :data:`ENGINE_MODULES`) while the driver imports the same, on the other cores. The actors
then start in those processes, already imported (the time it saves per job: docs/results.md,
"`make demo` from fresh clones"). Nothing here imports torch: the entry imports this module
before anything heavy.
"""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from ...config import JobConfig

#: what the job's Ray workers import when they start, before an actor is placed in them
ENGINE_MODULES = ("recipe.fire_vla.engine.workers.actor", "recipe.fire_vla.engine.workers.teacher")

#: How long Ray keeps an idle prestarted worker (its default: 1 s). Ray stops idle workers beyond
#: the CPUs that no placement bundle holds, which are none once the job's bundles are placed: with
#: its default it stopped the preloaded workers a second after the bundles were placed and started
#: fresh processes for the actors (measured here: one bundle of 1 CPU on a 1-CPU cluster). A job
#: places its actors seconds after Ray starts; a worker idle for longer is stopped, and its actor
#: gets a fresh process, as without preloading.
PRESTARTED_KEEP_MS = 120_000

# Ray 2.x binds its GCS, raylet and worker gRPC servers to loopback only when the node address is
# 127.0.0.1, and picks that address only when its multi-node mode is off: this variable, read once
# when `ray` is first imported (ray/_private/ray_constants.py, ENABLE_RAY_CLUSTER). A passed
# `_node_ip_address="127.0.0.1"` is rewritten to the external address, and with it every server
# listens on all interfaces. Token authentication (on by default since Ray 2.59) stays as Ray ships it.
LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _worker_env() -> dict[str, str]:
    """The Ray workers' environment: loopback process groups, and the driver's checkout on the path."""
    # Workers import the recipe from the same checkout as the driver, installed or not.
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    paths = (root, *os.environ.get("PYTHONPATH", "").split(os.pathsep))
    return {
        "GLOO_SOCKET_IFNAME": "lo",
        "NCCL_SOCKET_IFNAME": "lo",
        "PYTHONPATH": os.pathsep.join(dict.fromkeys(p for p in paths if p)),
    }


def _start_private_cluster(
    ray, num_cpus: int, num_gpus: int | None, object_store_mb: int, preload: Sequence[str]
) -> None:
    """Start this job's own single-node Ray (no dashboard, a short private temp dir). Ray prestarts
    a worker per CPU (as many at once as the machine has cores); with ``preload``, each imports
    those modules as it starts, and Ray keeps them while idle for :data:`PRESTARTED_KEEP_MS`."""
    # RAY_ADDRESS (common on clusters) would make ray.init join that cluster, or refuse num_cpus:
    # the private cluster is what this job asked for (trainer.ray_address joins one)
    ignored = os.environ.pop("RAY_ADDRESS", None)
    if ignored:
        print(
            f"RAY_ADDRESS={ignored} ignored: this job starts its own private Ray cluster "
            "(trainer.ray_address=... joins a running one)",
            flush=True,
        )
    # The workers inherit the environment from the driver here, not from a job runtime_env: Ray
    # hands an actor one of the workers it prestarts (one per CPU) only when the job has no
    # runtime_env, else it starts a fresh process for it (1.3 s instead of 0.3 s, measured here,
    # and the preloaded imports lost).
    os.environ.update(_worker_env())
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay short
    _PRIVATE_TEMP_DIRS.append(temp)
    ray.init(
        num_cpus=num_cpus,
        num_gpus=num_gpus,
        include_dashboard=False,
        _temp_dir=temp,
        object_store_memory=object_store_mb * 1024 * 1024,
        log_to_driver=True,
        _system_config={
            "preload_python_modules": list(preload),
            "idle_worker_killing_time_threshold_ms": PRESTARTED_KEEP_MS,
        }
        if preload
        else None,
    )
    from ...signals import install_stop_handlers

    install_stop_handlers()  # Ray's core worker took SIGTERM over (its handler aborts the driver)


def init_ray(
    num_cpus: int,
    object_store_mb: int = 256,
    num_gpus: int | None = None,
    address: str = "",
    preload: Sequence[str] = (),
) -> bool:
    """Ray for a job: a private single-node cluster (``address`` empty), else join ``address``.

    Returns True when this call started or joined Ray (the caller then shuts it down). An already
    initialised Ray must have room for ``num_cpus`` actors, or actors would wait forever.
    The private cluster listens on loopback only, with no dashboard, when this process had not
    imported ``ray`` before (docs/security.md, "Ray and security"); joining uses the cluster's token.
    ``num_gpus`` None lets Ray detect the GPUs. The workers of a private cluster import the modules
    ``preload`` names as they start (:func:`_start_private_cluster`; a joined cluster's are its own).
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
    if address:
        ray.init(address=address, runtime_env={"env_vars": _worker_env()}, log_to_driver=True)
        return True
    _start_private_cluster(ray, num_cpus, num_gpus, object_store_mb, preload)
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


def role_threads(world_size: int) -> tuple[int, int]:
    """The torch threads of each actor rank and of the teacher. The job has ``OMP_NUM_THREADS``
    threads where it was given that (the demo runs independent stages side by side, each with its
    share of the cores, and the actors it places keep to that share), else every core. The ranks
    run together and share them; the teacher runs alone, between rollout and update, so it takes
    them all (a static split left half the machine idle)."""
    given = os.environ.get("OMP_NUM_THREADS", "")
    threads = int(given) if given.isdigit() and int(given) > 0 else (os.cpu_count() or 1)
    return max(1, threads // world_size), threads


def job_roles(cfg: JobConfig) -> int:
    """The Ray actors an RL job places: its actor ranks, plus the frozen teacher of a FIRE-VLA
    round (``pipeline.rl_job`` gives every ``algorithm=fire`` job one)."""
    return cfg.trainer.world_size + (1 if cfg.algorithm.name == "fire" else 0)


def preloads(device: str) -> tuple[str, ...]:
    """What a job's Ray workers import as they start: :data:`ENGINE_MODULES` on a CPU machine,
    nothing where the job may use a GPU. Ray sets a GPU actor's ``CUDA_VISIBLE_DEVICES`` when it
    places the actor, and a process that had initialised CUDA before would keep seeing every GPU;
    a fresh worker per actor rules that out (GPUs are not the start-up's bottleneck there)."""
    if device == "cuda":
        return ()
    if device == "auto" and any(glob.glob(pattern) for pattern in ("/dev/nvidia[0-9]*", "/dev/kfd")):
        return ()
    return ENGINE_MODULES


@contextmanager
def job_cluster(cfg: JobConfig) -> Iterator[None]:
    """The Ray cluster of a training command, started on entry, before the engine is imported, and
    shut down on exit when this call started it. An RL job's roles (:func:`job_roles`) get
    prestarted workers that import the engine (:func:`preloads`) while the driver does; its
    ``WorkerGroup`` then places its actors in them. ``stage=sft`` trains in this process: no Ray."""
    if cfg.stage == "sft":
        yield
        return
    t = cfg.trainer
    owns = init_ray(job_roles(cfg), t.object_store_mb, address=t.ray_address, preload=preloads(t.device))
    try:
        yield
    finally:
        if owns:
            from ...signals import deferred_stop

            with deferred_stop():
                shutdown_ray()
