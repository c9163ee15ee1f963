"""Files a run writes, written atomically (temp file, fsync, rename) and read back with clear errors.

Every JSON, JSONL and text file of the project and every directory published whole (a merged
model, a checkpoint) goes through here, so a kill at any moment leaves the old file or the new one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory (or file) so that a rename inside it survives a power loss."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomic JSON write; a non-JSON value fails before anything touches the disk."""
    try:
        text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=True)
    except TypeError as e:
        raise ValueError(f"atomic_write_json({path}): object is not JSON-serialisable: {e}") from e
    atomic_write_text(path, text + "\n")


def atomic_savefig(fig, path: str | os.PathLike, **kwargs) -> None:
    """``fig.savefig`` that leaves the old figure or the whole new one (a kill mid-write never
    leaves a 0-byte file behind a report's link); the format from ``path``'s suffix."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    atomic_write_bytes(path, buffer.getvalue())


def _map_leaves(obj: Any, fn) -> Any:
    """``obj`` (JSON-like: dicts, lists, tuples) with ``fn`` applied to every other value."""
    if isinstance(obj, dict):
        return {k: _map_leaves(v, fn) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_map_leaves(v, fn) for v in obj]
    return fn(obj)


def json_line(obj: Any) -> str:
    """One line of a ``.jsonl`` log in strict JSON: a non-finite number (NaN, inf) is written as
    ``null``, which every JSON reader accepts (bare ``NaN`` is a Python extension), and
    ``read_jsonl(path, null_as_nan=True)`` reads it back as NaN."""
    finite = _map_leaves(obj, lambda v: None if isinstance(v, float) and not math.isfinite(v) else v)
    return json.dumps(finite, allow_nan=False) + "\n"


def read_jsonl(path: str | os.PathLike, null_as_nan: bool = False) -> list[dict]:
    """The records of a ``.jsonl`` file; ``null_as_nan``: ``null`` read as NaN (a metrics log of
    :func:`json_line`; elsewhere null means "none", e.g. an evaluation candidate's waypoints). A
    last line cut by a kill is left out with one warning naming the file; any other line that is
    not a JSON object raises one ValueError naming the file and the line."""
    path = Path(path)
    lines = [(n, line) for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if line.strip()]
    rows = []
    for i, (n, line) in enumerate(lines):
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not a JSON object")
        except ValueError as err:
            if i == len(lines) - 1:
                warnings.warn(
                    f"{path}: line {n} is cut (a kill mid-write?); read without it", RuntimeWarning, stacklevel=2
                )
                break
            raise ValueError(f"{path}: line {n} is not a JSON record ({err})") from None
        rows.append(_map_leaves(row, lambda v: math.nan if v is None else v) if null_as_nan else row)
    return rows


def open_rgb(path: str | os.PathLike):
    """The image file at ``path``, decoded to RGB. A file PIL refuses (not an image, truncated,
    beyond PIL's decompression-bomb limit) raises one ValueError naming it; a missing one stays
    FileNotFoundError."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            return img.convert("RGB")
    except FileNotFoundError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise ValueError(f"image {path}: {type(err).__name__}: {err}") from None


def read_json(path: str | os.PathLike) -> Any:
    """The parsed JSON file; a file that is not valid JSON raises one ValueError naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except ValueError as e:  # JSONDecodeError (e.g. cut by a kill) or bad UTF-8
        raise ValueError(f"{path}: invalid JSON ({e})") from None


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirnames, filenames in os.walk(root):
        for name in filenames:
            fsync_dir(os.path.join(dirpath, name))  # an O_RDONLY fsync works for files too
        fsync_dir(dirpath)


def publish_dir(staging: Path, final: Path) -> None:
    """fsync `staging` and rename it to `final`, replacing an existing `final`.

    rename(2) cannot replace a non-empty directory, so an existing one is first moved aside and
    deleted only after the new one is in place.
    """
    _fsync_tree(staging)
    old = final.with_name(f"{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(staging, final)
    fsync_dir(final.parent)
    if old.exists():
        shutil.rmtree(old)


@contextlib.contextmanager
def atomic_dir(final_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a staging directory `<final_dir>.tmp-<pid>`; publish it as `final_dir` on success.

    On an exception the staging directory is removed and an existing `final_dir` is left untouched.
    """
    final = Path(final_dir)
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = final.with_name(f"{final.name}.tmp-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        yield staging
        publish_dir(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


class JobLockedError(RuntimeError):
    """Another live process holds the directory (:func:`job_lock`)."""


@contextlib.contextmanager
def job_lock(directory: str | os.PathLike, what: str = "job", wait: bool = False) -> Iterator[None]:
    """Hold ``directory`` for this process: an exclusive ``flock`` on ``.<name>.lock`` beside it
    (beside, so that nothing that rewrites the directory can drop the lock). The kernel releases
    it when the process ends, however it ends, so the lock of a killed job never blocks a rerun.
    A second process fails at once with :class:`JobLockedError` naming the holder's pid and
    command (``wait``: it waits for the holder instead). Why not a pid file: a stale pid can be
    reused; an flock cannot outlive its holder."""
    import fcntl
    import sys

    target = Path(directory)
    target.parent.mkdir(parents=True, exist_ok=True)
    path = target.with_name(f".{target.name}.lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip() or "unknown process"
        os.close(fd)
        raise JobLockedError(
            f"{target}: another {what} is running on it ({holder}); wait for it to end or stop it (lock file {path})"
        ) from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}: {' '.join([sys.executable, *sys.argv])}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the flock; the file stays, holding the last holder's line
