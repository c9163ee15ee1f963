"""Atomic writes: a failed or interrupted write leaves the old file or directory, never a partial one."""

import json
import os

import pytest

from recipe.fire_vla import files


def test_atomic_write_bytes_failed_replace_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "state.bin"
    files.atomic_write_bytes(target, b"old")

    def crash(src, dst):
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(files.os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        files.atomic_write_bytes(target, b"new and longer")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.bin"]  # no temp file left


def test_atomic_write_json_and_text(tmp_path):
    files.atomic_write_json(tmp_path / "a.json", {"b": 1, "a": [0.5]})
    assert json.loads((tmp_path / "a.json").read_text()) == {"a": [0.5], "b": 1}
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        files.atomic_write_json(tmp_path / "a.json", {"x": object()})
    assert json.loads((tmp_path / "a.json").read_text()) == {"a": [0.5], "b": 1}
    files.atomic_write_text(tmp_path / "t.txt", "héllo")
    assert (tmp_path / "t.txt").read_bytes() == "héllo".encode()


def test_atomic_dir_exception_keeps_old_dir(tmp_path):
    final = tmp_path / "hf"
    with files.atomic_dir(final) as staging:
        assert staging.name == f"hf.tmp-{os.getpid()}"
        (staging / "w.txt").write_text("v1")
    with pytest.raises(RuntimeError, match="mid-write"):
        with files.atomic_dir(final) as staging:
            (staging / "w.txt").write_text("v2 partial")
            raise RuntimeError("mid-write")
    assert (final / "w.txt").read_text() == "v1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hf"]


def test_atomic_dir_replaces_existing_dir(tmp_path):
    final = tmp_path / "hf"
    with files.atomic_dir(final) as staging:
        (staging / "old_only.txt").write_text("x")
    with files.atomic_dir(final) as staging:
        (staging / "w.txt").write_text("v2")
    assert sorted(p.name for p in final.iterdir()) == ["w.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hf"]
