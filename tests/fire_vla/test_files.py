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


HOLD = """
import sys, time
from recipe.fire_vla.files import job_lock
with job_lock(sys.argv[1], "rl job"):
    print("held", flush=True)
    time.sleep(600)
"""


def test_one_job_per_job_dir_across_real_processes(tmp_path):
    """Issue 22, case 1: a second job on a job dir fails at once, before writing anything, naming
    the holder's pid and command; the lock of a SIGKILLed holder never blocks the next job."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(run / "grpo")], cwd=root, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        second = subprocess.run(
            [sys.executable, "-m", "recipe.fire_vla", "algorithm=grpo", "preset=smoke", f"run_dir={run}"],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert second.returncode == 1
        last = second.stderr.strip().splitlines()[-1]
        assert last.startswith(f"error: {run / 'grpo'}: another rl job is running on it (pid {holder.pid}: ")
        assert "-c" in last and f"lock file {run / '.grpo.lock'}" in last
        # no data, no config, no job dir (hydra/: Hydra's own log dir, made before the entry runs)
        assert sorted(p.name for p in run.iterdir()) == [".grpo.lock", "hydra"]
    finally:
        holder.kill()  # SIGKILL: no clean-up code runs; the kernel drops the flock
        holder.wait()
    with files.job_lock(run / "grpo", "rl job"):
        assert f"pid {os.getpid()}: " in (run / ".grpo.lock").read_text()
    with files.job_lock(run / "data", "dataset writer", wait=True):  # the waiting form, uncontended
        pass


def test_jsonl_logs_are_strict_json_and_read_back_with_nan(tmp_path):
    import math

    from recipe.fire_vla.files import json_line, read_jsonl

    path = tmp_path / "metrics.jsonl"
    rows = [{"update": 0, "mean_l2": float("nan"), "list": [1.0, float("inf")]}, {"update": 1, "mean_l2": 0.5}]
    path.write_text("".join(json_line(r) for r in rows))
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
    assert [json.loads(line) for line in path.read_text().splitlines()][0] == {
        "update": 0,
        "mean_l2": None,
        "list": [1.0, None],
    }
    back = read_jsonl(path, null_as_nan=True)
    assert math.isnan(back[0]["mean_l2"]) and math.isnan(back[0]["list"][1]) and back[1] == rows[1]
    with open(path, "a") as f:
        f.write('{"update": 2, "rew')  # the line a kill cut
    with pytest.warns(RuntimeWarning, match=r"metrics.jsonl: line 3 is cut \(a kill mid-write\?\); read without it"):
        assert len(read_jsonl(path)) == 2
    path.write_text('{"update": 0}\nnot json\n{"update": 1}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2 is not a JSON record"):
        read_jsonl(path)


def test_a_figure_is_written_whole_or_not_at_all(tmp_path):
    from matplotlib.figure import Figure

    from recipe.fire_vla.files import atomic_savefig

    path = tmp_path / "figures" / "curve.png"
    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    atomic_savefig(fig, path, dpi=50)
    old = path.read_bytes()
    assert old.startswith(b"\x89PNG")

    class Dies(Figure):
        def savefig(self, fname, **kwargs):  # a kill while matplotlib renders and writes
            fname.write(b"\x89PNG partial")
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_savefig(Dies(), path, dpi=50)
    assert path.read_bytes() == old and [p.name for p in path.parent.iterdir()] == ["curve.png"]
