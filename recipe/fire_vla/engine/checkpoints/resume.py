"""Finding a training checkpoint to resume from: the step directories under a job's
``checkpoints/``, and whether one is intact (:func:`checkpoint_problem`). Writing and loading the
state is :mod:`.checkpoint`'s (its docstring has the layout); this module is what the job's driver
needs (``trainer.resume``), without the sharded-state machinery the workers import.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import torch

from ...files import read_json

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
#: written last into a checkpoint: a step directory without it is a save that did not finish
META_FILE = "meta.json"
STEP_DIR = re.compile(r"^step_(\d+)$")


def step_dir(root: str | os.PathLike, step: int) -> Path:
    return Path(root) / f"step_{step:06d}"


def is_complete(path: str | os.PathLike) -> bool:
    """A checkpoint is complete exactly when its meta.json exists (written last)."""
    return (Path(path) / META_FILE).is_file()


def list_checkpoints(root: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints under `root` as (step, path), oldest first."""
    return [(step, path) for step, path in step_dirs(root) if is_complete(path)]


def step_dirs(root: str | os.PathLike) -> list[tuple[int, Path]]:
    """Every ``step_NNNNNN`` directory under `root` as (step, path), oldest first, complete or not."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(
        (int(m.group(1)), child) for child in root.iterdir() if (m := STEP_DIR.match(child.name)) and child.is_dir()
    )


def _shard_problem(dcp_dir: Path) -> str | None:
    """What is wrong with a DCP directory: its .metadata, or a shard it names missing or short."""
    metadata = dcp_dir / ".metadata"
    if not metadata.is_file():
        return f"{metadata} is missing"
    # here, not at the top: the job's driver imports this module and reads DCP metadata only when
    # there is a checkpoint to resume from (it imports torch.distributed.checkpoint)
    from .dcp_metadata import UnsafeCheckpointError, load_metadata

    try:
        storage = load_metadata(metadata).storage_data
    except UnsafeCheckpointError:
        raise  # not a cut save: never skipped as one (latest_checkpoint), always one error
    except Exception as e:  # a cut pickle raises whatever unpickling hit (EOFError, UnpicklingError, ...)
        return f"{metadata} cannot be read ({type(e).__name__}: {e})"
    needed: dict[str, int] = {}
    for info in storage.values():
        needed[info.relative_path] = max(needed.get(info.relative_path, 0), info.offset + info.length)
    for name, size in sorted(needed.items()):
        shard = dcp_dir / name
        try:
            have = shard.stat().st_size
        except OSError:
            return f"{shard} is missing"
        if have < size:
            return f"{shard} is truncated ({have} of {size} bytes)"
    return None


def checkpoint_problem(path: str | os.PathLike) -> str | None:
    """Why the checkpoint at `path` cannot be resumed from, or None when it is intact: meta.json
    (written last) is there with this format, every JSON file parses, scheduler.pt loads, and the
    DCP .metadata is there with every shard it names complete. A file that names code a checkpoint
    never holds raises :class:`.dcp_metadata.UnsafeCheckpointError` instead (nothing of it runs)."""
    path = Path(path)
    if not (path / META_FILE).is_file():
        return f"{path / META_FILE} is missing (a save that did not finish)"
    try:
        meta = read_json(path / META_FILE)
        if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
            return (
                f"{path / META_FILE}: format {meta.get('format') if isinstance(meta, dict) else meta!r}, "
                f"expected {CHECKPOINT_FORMAT}"
            )
        for name in ["extra.json", *sorted(f"rng/{p.name}" for p in (path / "rng").glob("*.json"))]:
            read_json(path / name)
    except (OSError, ValueError) as e:
        return str(e)
    try:
        torch.load(path / "scheduler.pt", weights_only=True)
    except Exception as e:  # missing or cut: torch raises OSError, RuntimeError or an unpickling error
        return f"{path / 'scheduler.pt'} cannot be read ({type(e).__name__}: {e})"
    return _shard_problem(path / "dcp")


def latest_checkpoint(root: str | os.PathLike) -> Path | None:
    """Newest intact checkpoint under `root` (:func:`checkpoint_problem`), or None. Each newer one
    that is not intact is skipped with a warning naming its path and what is wrong with it."""
    for _step, path in reversed(step_dirs(root)):
        problem = checkpoint_problem(path)
        if problem is None:
            return path
        log.warning("skipping checkpoint %s: %s", path, problem)
    return None


def resolve_resume(root: str | os.PathLike, resume: str) -> Path | None:
    """'auto' -> newest intact checkpoint under `root` (None if there is none; broken newer ones
    are skipped with a warning); 'never' -> None; anything else is a checkpoint path, which must
    be intact."""
    if resume == "auto":
        return latest_checkpoint(root)
    if resume == "never":
        return None
    problem = checkpoint_problem(resume)
    if problem is not None:
        raise ValueError(f"resume={resume!r}: not a complete checkpoint: {problem}")
    return Path(resume)
