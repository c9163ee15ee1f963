"""Reading a DCP checkpoint's ``.metadata`` without running code from it.

torch's ``FileSystemReader.read_metadata`` is a bare ``pickle.load``: a crafted ``.metadata`` whose
object reduces to ``os.system`` runs its command when a job merely checks the checkpoint. torch's own
``weights_only`` unpickler does not cover DCP's metadata classes, so this module keeps a restricted
unpickler that admits only the names a checkpoint's metadata is made of (DCP's metadata dataclasses,
``torch.Size``, dtypes, layouts, paths) and refuses any other with :class:`UnsafeCheckpointError`,
before anything is called. :class:`SafeFileSystemReader` is DCP's reader with that unpickler; every
read of a checkpoint (the resume check and the load) goes through it.
"""

from __future__ import annotations

import collections
import pathlib
import pickle
from pathlib import Path

import torch
import torch.distributed.checkpoint.filesystem as dcp_filesystem
import torch.distributed.checkpoint.metadata as dcp_metadata
import torch.serialization
from torch.distributed.checkpoint import FileSystemReader


class UnsafeCheckpointError(ValueError):
    """A checkpoint file names something a checkpoint never holds (a crafted or foreign file)."""


def _admitted() -> dict[tuple[str, str], object]:
    names = {
        ("torch.distributed.checkpoint.metadata", n): getattr(dcp_metadata, n)
        for n in (
            "Metadata",
            "MetadataIndex",
            "StorageMeta",
            "TensorProperties",
            "TensorStorageMetadata",
            "BytesStorageMetadata",
            "ChunkStorageMetadata",
            "_MEM_FORMAT_ENCODING",
        )
        if hasattr(dcp_metadata, n)
    }
    names[("torch.distributed.checkpoint.filesystem", "_StorageInfo")] = dcp_filesystem._StorageInfo
    names[("torch", "Size")] = torch.Size
    # a layout is pickled as this lookup by name (torch's own weights_only unpickler admits it too)
    names[("torch.serialization", "_get_layout")] = torch.serialization._get_layout
    names[("collections", "OrderedDict")] = collections.OrderedDict
    for cls in ("Path", "PosixPath", "WindowsPath", "PurePath", "PurePosixPath", "PureWindowsPath"):
        names[("pathlib", cls)] = getattr(pathlib, cls)
    return names


_ADMITTED = _admitted()


class _MetadataUnpickler(pickle.Unpickler):
    def __init__(self, file, source: Path):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str):
        if (module, name) in _ADMITTED:
            return _ADMITTED[(module, name)]
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        raise UnsafeCheckpointError(
            f"{self.source}: names {module}.{name}, which checkpoint metadata never holds; refused "
            "without unpickling it (a crafted or foreign file: delete the checkpoint or restore it)"
        )


def load_metadata(path: str | Path):
    """The DCP ``Metadata`` object pickled at ``path``, through the restricted unpickler."""
    path = Path(path)
    with open(path, "rb") as f:
        return _MetadataUnpickler(f, path).load()


class SafeFileSystemReader(FileSystemReader):
    """DCP's file-system reader whose metadata read is :func:`load_metadata`."""

    def read_metadata(self, *args, **kwargs):
        # the same file torch's reader opens (a rank's own metadata when one is asked for)
        metadata = load_metadata(self._get_metadata_path(kwargs.get("rank")))
        if getattr(metadata, "storage_meta", None) is None:
            metadata.storage_meta = dcp_metadata.StorageMeta()
        metadata.storage_meta.load_id = self.load_id
        return metadata
