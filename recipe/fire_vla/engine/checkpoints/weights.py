"""Weight identity: content hashes of weights and HF directories, and the trusted ``done.json``.

A finished job's ``done.json`` stores the hash of the weights it wrote; a later run trusts the
file (and skips the job) only when the weights on disk still hash to it.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from ...files import read_json

if TYPE_CHECKING:  # torch loads where tensors are hashed: the round controller only reads done.json
    import torch

log = logging.getLogger(__name__)


def dir_bytes(path: str | os.PathLike) -> int:
    """Bytes of all files under ``path`` (the disk a checkpoint takes)."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def tensors_hash(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 over (name, dtype, shape, raw bytes) of each tensor, names sorted: independent of file
    layout, sharding into files and metadata."""
    import torch

    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        header = f"{name}|{tensor.dtype}|{tuple(tensor.shape)}\n"
        digest.update(header.encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def dir_weights_hash(directory: str | os.PathLike) -> str:
    """`tensors_hash` of all tensors in the `*.safetensors` files of an HF directory."""
    from safetensors.torch import load_file

    files = sorted(Path(directory).glob("*.safetensors"))
    if not files:
        raise ValueError(f"dir_weights_hash: no *.safetensors files in {directory}")
    tensors: dict[str, torch.Tensor] = {}
    for file in files:
        for name, tensor in load_file(file).items():
            if name in tensors:
                raise ValueError(f"dir_weights_hash: tensor {name} appears in two files of {directory}")
            tensors[name] = tensor
    return tensors_hash(tensors)


def trusted_summary(done_file: str | os.PathLike, model_dir: str | os.PathLike, hash_key: str) -> dict | None:
    """The summary in a finished job's `done_file`, trusted only when the merged weights in
    `model_dir` hash (:func:`dir_weights_hash`) to the value it stores under `hash_key`.

    None when there is no `done_file`, and None with a warning saying why when it cannot be
    trusted (unreadable, no hash, weights missing, truncated or changed): the job is then redone
    from its newest intact state instead of being reported finished.
    """
    from safetensors import SafetensorError

    done_file = Path(done_file)
    if not done_file.exists():
        return None
    try:
        summary = read_json(done_file)
        expected = summary.get(hash_key) if isinstance(summary, dict) else None
        if not isinstance(expected, str):
            raise ValueError(f"no {hash_key!r} weights hash")
        if not (Path(model_dir) / "config.json").is_file():
            raise ValueError(f"{Path(model_dir) / 'config.json'} is missing")
        actual = dir_weights_hash(model_dir)
    except (OSError, ValueError, SafetensorError) as e:
        log.warning("not trusting %s: %s; redoing the job", done_file, e)
        return None
    if actual != expected:
        log.warning(
            "not trusting %s: the weights in %s hash to %s, it says %s; redoing the job",
            done_file,
            model_dir,
            actual,
            expected,
        )
        return None
    return summary
