"""Checkpoints: sharded training state and the merged HF export (finding one to resume from:
:mod:`.resume`; weight hashes: :mod:`.weights`).

Files are written with :mod:`recipe.fire_vla.files` (atomic writes).

Layout of one training checkpoint (`root/step_000004/`)::

    dcp/            torch.distributed.checkpoint shards (each rank writes its own) + .metadata
    scheduler.pt    LR scheduler state (rank 0)
    extra.json      trainer state: update count, sampler position, metrics so far (rank 0)
    rng/rank_00000.json   each rank's torch / numpy / python (/ cuda) RNG states
    meta.json       written last: a directory without it is incomplete and ignored

Every rank writes into the same staging directory `step_000004.tmp`; rank 0 renames it to the final
name only after all shards are on disk, so a kill at any moment leaves either a complete checkpoint
or no checkpoint of that step. Assumes all ranks see one shared filesystem. Resume checks more
than meta.json (:func:`checkpoint_problem`: JSON files, scheduler.pt, DCP metadata and shard
sizes), so a checkpoint damaged after the fact is skipped with a warning, not loaded.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import random
import re
import shutil
import time
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_state_dict,
    set_state_dict,
)

from ...errors import CheckpointWriteError, NonFiniteError
from ...files import (
    atomic_dir,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    fsync_dir,
    publish_dir,
    read_json,
)
from ..models.model import save_processor
from .dcp_metadata import SafeFileSystemReader
from .resume import (
    CHECKPOINT_FORMAT,
    META_FILE,
    STEP_DIR,
    checkpoint_problem,
    is_complete,
    list_checkpoints,
    step_dir,
)

log = logging.getLogger(__name__)

_LEFTOVER_DIR = re.compile(r"^step_\d+\.(tmp(-[\w-]+)?|old-\d+)$")  # staging / moved-aside dirs of a killed save


# --------------------------------------------------------------------------- RNG state


def capture_rng_state() -> dict:
    """This process's torch / numpy / python (and current CUDA device) RNG states, JSON-ready."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state().tolist(),
        "numpy": {
            "name": np_state[0],
            "keys": np_state[1].tolist(),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": [py_version, list(py_internal), py_gauss],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state().tolist()
    return state


def restore_rng_state(state: Mapping) -> None:
    """Inverse of `capture_rng_state`."""
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    n = state["numpy"]
    np.random.set_state(
        (n["name"], np.array(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    py_version, py_internal, py_gauss = state["python"]
    random.setstate((py_version, tuple(py_internal), py_gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(torch.tensor(state["cuda"], dtype=torch.uint8))


# --------------------------------------------------------------------------- sharded training state


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def _barrier() -> None:
    if _distributed():
        dist.barrier()


@contextlib.contextmanager
def _single_process_quiet() -> Iterator[None]:
    """DCP warns on every call without a process group; single-process use is intended here."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        yield


def _rank_and_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    actual = (dist.get_rank(), dist.get_world_size()) if _distributed() else (0, 1)
    if (rank is not None and rank != actual[0]) or (world_size is not None and world_size != actual[1]):
        raise ValueError(f"rank/world_size {rank}/{world_size} disagree with the process group {actual}")
    return actual


def _prune(root: Path, step: int, keep: int | None) -> None:
    """Rank 0, after publishing `step`: drop stale staging dirs, newer (abandoned) and surplus checkpoints.

    A checkpoint with a step above the one just written belongs to a run that was abandoned (started
    with resume='never' or from an older path); left in place, resume='auto' would pick it up later.
    """
    for child in root.iterdir():
        if _LEFTOVER_DIR.match(child.name) or (STEP_DIR.match(child.name) and not is_complete(child)):
            shutil.rmtree(child, ignore_errors=True)
    complete = list_checkpoints(root)
    newer = [path for s, path in complete if s > step]
    older = [path for s, path in complete if s <= step]
    surplus = older[:-keep] if keep is not None else []
    for path in newer + surplus:
        shutil.rmtree(path)
    if newer or surplus:
        fsync_dir(root)


def _check_save_args(step, keep) -> None:
    if not isinstance(step, int) or step < 0:
        raise ValueError(f"save_training_state: step must be an int >= 0, got {step!r}")
    if keep is not None and keep < 1:
        raise ValueError(f"save_training_state: keep must be >= 1 or None, got {keep!r}")


def _write_and_publish(staging: Path, final: Path, scheduler: Any, extra_text: str, step: int, world_size: int) -> None:
    """Rank 0's part of a save: the scheduler, ``extra`` and the meta file, then ``staging`` published as ``final``."""
    buffer = io.BytesIO()
    torch.save(scheduler.state_dict() if scheduler is not None else None, buffer)
    atomic_write_bytes(staging / "scheduler.pt", buffer.getvalue())
    atomic_write_text(staging / "extra.json", extra_text + "\n")
    meta = {"format": CHECKPOINT_FORMAT, "step": step, "world_size": world_size, "time": time.time()}
    atomic_write_json(staging / META_FILE, meta)
    publish_dir(staging, final)


def save_training_state(
    root: str | os.PathLike,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    extra: Mapping | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    keep: int | None = 3,
    writer: str = "",
) -> Path:
    """Write `root/step_{step:06d}` (collective: call on every rank). Returns the checkpoint path.

    Model + optimizer go through `get_state_dict` + `dcp.save` (each rank writes its own FSDP2
    shard; a plain module without a process group works too). `extra` must be JSON-serialisable
    (rank 0's copy is written). `keep`: number of newest checkpoints kept (None keeps all).
    `writer`: a name the ranks of one job share (the worker group's), which makes the staging
    directory `step_N.tmp-<writer>` its own. A failed write (a full disk, say) removes the staging
    directory, leaves the older checkpoints as they are and raises :class:`CheckpointWriteError`.
    """
    _check_save_args(step, keep)
    rank, world_size = _rank_and_world(rank, world_size)
    root = Path(root)
    final = step_dir(root, step)
    staging = final.with_name(final.name + ".tmp" + (f"-{writer}" if writer else ""))
    try:  # every rank checks its copy, so a bad `extra` fails everywhere before any collective
        extra_text = json.dumps(dict(extra or {}), indent=2, sort_keys=True)
    except TypeError as e:
        raise ValueError(f"save_training_state: extra is not JSON-serialisable: {e}") from e
    try:
        if rank == 0:
            root.mkdir(parents=True, exist_ok=True)
            if staging.exists():  # left by a run killed while saving this step
                shutil.rmtree(staging)
            (staging / "rng").mkdir(parents=True)
        _barrier()

        model_sd, optim_sd = get_state_dict(model, optimizer)
        with _single_process_quiet():
            dcp.save({"model": model_sd, "optim": optim_sd}, checkpoint_id=staging / "dcp", no_dist=not _distributed())
        atomic_write_json(staging / "rng" / f"rank_{rank:05d}.json", capture_rng_state())
        _barrier()

        if rank == 0:
            _write_and_publish(staging, final, scheduler, extra_text, step, world_size)
    except (Exception, CheckpointException) as err:  # torch's CheckpointException is a BaseException
        raise _write_error(final, staging, err) from err
    if rank == 0:
        _prune(root, step, keep)
    _barrier()  # nobody returns before the checkpoint is published
    return final


def check_finite(where: str, terms: dict, hint: str) -> None:
    """:class:`NonFiniteError` naming ``where`` and the first of ``terms`` (in order) that is not finite."""
    for name, value in terms.items():
        value = float(value)
        if not math.isfinite(value):
            raise NonFiniteError(
                f"{where}: {name} is {value}: stopped before the step, nothing applied or saved; {hint}"
            )


def _os_errors(err: BaseException):
    """The OSErrors behind ``err``: its cause chain and, for torch's ``CheckpointException``, the
    per-rank failures it collects (torch's own writer reports a full disk as a RuntimeError)."""
    seen, todo = set(), [err]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, OSError):
            yield e
        failures = getattr(e, "failures", None)
        if isinstance(failures, dict):
            todo += [f[0] if isinstance(f, tuple) else f for f in failures.values()]
        todo += [e.__cause__, e.__context__]


def _write_error(final: Path, staging: Path, err: Exception) -> CheckpointWriteError:
    """One error naming the checkpoint and why (``no space left on device`` when the disk is full,
    else the OS error); the staging directory is removed first, so a full disk is freed again."""
    free = shutil.disk_usage(next(p for p in (staging, *staging.parents) if p.exists())).free
    shutil.rmtree(staging, ignore_errors=True)
    causes = list(_os_errors(err))
    if free < 1 << 20 or any(e.errno == errno.ENOSPC for e in causes):
        code, why = errno.ENOSPC, f"no space left on device ({free} bytes free while writing)"
    else:
        cause = causes[0] if causes else err
        code, why = getattr(cause, "errno", None), f"{type(cause).__name__}: {cause}"
    return CheckpointWriteError(
        code, f"checkpoint {final}: {why}; removed the partial save {staging.name}, older checkpoints are intact"
    )


def load_training_state(
    path: str | os.PathLike,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    restore_rng: bool = True,
) -> dict:
    """Load a checkpoint written by `save_training_state` (collective). Returns its `extra` dict.

    The model must be built (and sharded) the same way as when saving; DCP reshards when the world
    size changed. This rank's RNG states are restored when the checkpoint has a file for this rank.
    """
    path = Path(path)
    problem = checkpoint_problem(path)
    if problem is not None:
        raise ValueError(f"load_training_state: {path} is not a complete checkpoint: {problem}")
    meta = read_json(path / META_FILE)
    rank, world_size = _rank_and_world(None, None)

    model_sd, optim_sd = get_state_dict(model, optimizer)
    state = {"model": model_sd, "optim": optim_sd}
    with _single_process_quiet():
        # DCP's own reader unpickles .metadata with the full unpickler: ours admits only metadata types
        dcp.load(state, storage_reader=SafeFileSystemReader(path / "dcp"), no_dist=not _distributed())
    set_state_dict(model, optimizer, model_state_dict=state["model"], optim_state_dict=state["optim"])

    scheduler_state = torch.load(path / "scheduler.pt", weights_only=True)
    if scheduler is not None and scheduler_state is not None:
        scheduler.load_state_dict(scheduler_state)
    rng_file = path / "rng" / f"rank_{rank:05d}.json"
    if restore_rng and rng_file.is_file():
        restore_rng_state(read_json(rng_file))
    elif restore_rng:
        log.warning(
            "checkpoint %s has no RNG state for rank %d (saved with world size %s)", path, rank, meta["world_size"]
        )
    if meta["world_size"] != world_size:
        log.warning("resuming %s saved with world size %s on world size %s", path, meta["world_size"], world_size)
    return read_json(path / "extra.json")


# --------------------------------------------------------------------------- merged HF export


def full_model_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Unsharded model weights on CPU, on rank 0 only (other ranks get {}). Collective for FSDP2."""
    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    return get_model_state_dict(model, options=options)


def _alias_tied_weights(model: torch.nn.Module, state_dict: dict[str, torch.Tensor]) -> None:
    """Make tied weights share one tensor again (the full gather copies them apart), so that
    `save_pretrained` writes each once; they must hold equal values."""
    for target, source in (getattr(model, "all_tied_weights_keys", None) or {}).items():
        if target in state_dict and source in state_dict:
            if not torch.equal(state_dict[target], state_dict[source]):
                raise ValueError(f"save_merged_hf: tied weights {target} and {source} differ")
            state_dict[target] = state_dict[source]


def save_merged_hf(
    model: torch.nn.Module,
    out_dir: str | os.PathLike,
    config_source: Any = None,
    processor: Any = None,
    rank: int | None = None,
    card: str | None = None,
) -> Path | None:
    """Write a loadable HF directory (config, generation config, safetensors, processor files, and
    the model card `card` as README.md: engine/models/model_card.py).

    Collective for FSDP2 models (the full state dict is gathered); rank 0 writes `out_dir`
    atomically, the card inside the same staging dir. `config_source`: a `PretrainedConfig` or an
    HF directory whose config replaces `model.config` in the export. Returns `out_dir` on rank 0,
    None elsewhere.
    """
    if not hasattr(model, "save_pretrained") or not hasattr(model, "config"):
        raise ValueError(f"save_merged_hf: {type(model).__name__} is not a transformers PreTrainedModel")
    rank, _world_size = _rank_and_world(rank, None)
    state_dict = full_model_state_dict(model)
    if rank == 0:
        _alias_tied_weights(model, state_dict)
        config = model.config
        if config_source is not None:
            from transformers import AutoConfig

            config = (
                config_source
                if not isinstance(config_source, (str, os.PathLike))
                else AutoConfig.from_pretrained(config_source)
            )
        saved_config, model.config = model.config, config
        try:
            with atomic_dir(out_dir) as staging:
                model.save_pretrained(staging, state_dict=state_dict)
                if processor is not None:
                    save_processor(processor, staging)
                if card is not None:
                    (staging / "README.md").write_text(card)
        finally:
            model.config = saved_config
    _barrier()
    return Path(out_dir) if rank == 0 else None
