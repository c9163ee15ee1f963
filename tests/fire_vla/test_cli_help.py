"""Every entry a user types answers --help with its usage (exit 0), and a controller's bad override
is one line before any stage starts (issue 46, case 6)."""

import subprocess
import sys

import pytest

from recipe.fire_vla.__main__ import stopped_text

CONTROLLERS = ("rounds", "study", "demo")


def _run(*args, cwd):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_the_job_entry_help_names_the_stages_round_and_the_controllers(tmp_path):
    out = _run("-m", "recipe.fire_vla", "--help", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    for text in ("stage=sft", "+round=K", "stage=pretrain", "stage=eval", "recipe.fire_vla.rounds", "preset="):
        assert text in out.stdout, text
    assert "verl" not in out.stdout and "== Config ==" not in out.stdout  # no host group, no config dump
    assert len(out.stdout.splitlines()) < 40


@pytest.mark.parametrize("name", CONTROLLERS)
def test_a_controller_answers_help_and_refuses_a_bad_key_in_one_line(name, tmp_path):
    out = _run("-m", f"recipe.fire_vla.{name}", "--help", cwd=tmp_path)
    assert out.returncode == 0 and f"python -m recipe.fire_vla.{name}" in out.stdout, out.stderr
    assert "key=value" in out.stdout
    for bad, said in (("nope=1", "Key 'nope' not in"), ("optim.lr=abc", "could not be converted"), ("a=[", "a=[")):
        out = _run("-m", f"recipe.fire_vla.{name}", f"run_dir={tmp_path / 'run'}", bad, cwd=tmp_path)
        assert out.returncode == 1, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("config error: "), out.stderr
        assert said in lines[0] or "no viable alternative" in lines[0], lines[0]
        assert not (tmp_path / "run").exists()  # refused before anything ran


def test_a_stopped_stage_says_what_it_left():
    assert "resumes from the last checkpoint" in stopped_text("rl")
    assert "resumes from the last checkpoint" in stopped_text("sft")
    assert "Ray" not in stopped_text("report") and "previous output" in stopped_text("report")
    assert "previous output" in stopped_text("calibrate")
    assert ".partial" in stopped_text("eval")
    assert "Ray" not in stopped_text("pretrain")
