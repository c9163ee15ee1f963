"""Independent stages side by side (signals.run_children) and the demo's evaluation phase built on it.

The children are real processes (small Python scripts). Concurrency is shown by a rendezvous that
only two processes running at once can complete, never by timing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from recipe.fire_vla.signals import Child, run_children

ROOT = Path(__file__).resolve().parents[2]

# Checks that the files in NEED exist, writes `name` into DIR, waits (up to 60 s) for the files in
# WAIT, checks that none of ABSENT exists, prints the torch threads it was given, writes
# `name.end` and exits with CODE.
SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    d, name, wait, absent, need, code = *sys.argv[1:6], int(sys.argv[6])
    for other in filter(None, need.split(",")):
        if not os.path.exists(os.path.join(d, other)):
            sys.exit(f"{name}: started before {other}")
    open(os.path.join(d, name), "w").close()
    deadline = time.time() + 60
    for other in filter(None, wait.split(",")):
        while not os.path.exists(os.path.join(d, other)):
            if time.time() > deadline:
                sys.exit(f"{name}: {other} never started")
            time.sleep(0.02)
    for other in filter(None, absent.split(",")):
        if os.path.exists(os.path.join(d, other)):
            sys.exit(f"{name}: {other} ran beside it")
    print(f"{name} threads={os.environ.get('OMP_NUM_THREADS')},{os.environ.get('MKL_NUM_THREADS')}")
    open(os.path.join(d, name + ".end"), "w").close()
    sys.exit(code)
    """
)


def _child(tmp: Path, name: str, wait="", absent="", need="", code=0, after=None) -> Child:
    cmd = [sys.executable, "-c", SCRIPT, str(tmp), name, wait, absent, need, str(code)]
    return Child(name, cmd, tmp / "logs" / f"{name}.log", after=after)


def test_stages_run_side_by_side_up_to_the_width_each_with_its_threads_and_log(tmp_path, capsys):
    # a and b can only finish together (each waits for the other); c must not start beside them
    stages = [
        _child(tmp_path, "a", wait="b", absent="c"),
        _child(tmp_path, "b", wait="a", absent="c"),
        _child(tmp_path, "c"),
    ]
    assert run_children(stages, width=2, threads=1) == {"a": 0, "b": 0, "c": 0}
    for name in "abc":
        assert (tmp_path / "logs" / f"{name}.log").read_text().strip() == f"{name} threads=1,1"
    out = capsys.readouterr().out
    assert f"=== a: started, output in {tmp_path / 'logs' / 'a.log'}" in out
    assert "=== c: done in" in out


def test_one_at_a_time_a_stage_without_a_log_writes_here_with_the_threads_it_has(tmp_path, monkeypatch, capfd):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    stages = [Child("a", _child(tmp_path, "a").cmd), Child("b", _child(tmp_path, "b", need="a.end").cmd)]
    assert run_children(stages, width=1) == {"a": 0, "b": 0}
    out = capfd.readouterr().out
    assert "a threads=None,7" in out and "b threads=None,7" in out and "=== a: python -c" in out


def test_a_stage_waits_for_the_one_it_comes_after_and_is_skipped_when_that_failed(tmp_path):
    # room for all three at once, but "second" starts only after "first" ended, and "first" waits
    # for "gate" to start: an ignored `after` would have started "second" beside them
    ok = [
        _child(tmp_path, "first", wait="gate", absent="second"),
        _child(tmp_path, "second", need="first.end", after="first"),
        _child(tmp_path, "gate"),
    ]
    assert run_children(ok, width=3, threads=1) == {"first": 0, "gate": 0, "second": 0}

    failing = [
        _child(tmp_path, "broken", code=3),
        _child(tmp_path, "needs_broken", after="broken"),
        _child(tmp_path, "independent"),
    ]
    status = run_children(failing, width=2, threads=1)
    assert status == {"broken": 3, "independent": 0}  # the dependent never ran, the other ran to the end
    assert not (tmp_path / "needs_broken").exists()


def test_a_prerequisite_that_is_not_among_the_stages_counts_as_done(tmp_path):
    assert run_children([_child(tmp_path, "x", after="finished earlier")], width=2, threads=1) == {"x": 0}


def test_a_stop_goes_on_to_every_running_stage(tmp_path):
    """SIGTERM to the controller reaches both running stages, which stop cleanly; the controller
    exits 128 + SIGTERM (controller_main), as the demo does with its training stages."""
    child = textwrap.dedent(
        """
        import os, signal, sys, time
        d, name = sys.argv[1], sys.argv[2]
        signal.signal(signal.SIGTERM, lambda *a: (open(os.path.join(d, name + ".stopped"), "w").close(), sys.exit(0)))
        open(os.path.join(d, name), "w").close()
        time.sleep(120)
        """
    )
    controller = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        from recipe.fire_vla.signals import Child, controller_main, run_children
        d = {str(tmp_path)!r}
        stages = [Child(n, [sys.executable, "-c", {child!r}, d, n], Path(d) / (n + ".log")) for n in ("a", "b")]
        controller_main(lambda overrides: run_children(stages, width=2, threads=1), [])
        """
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", controller], cwd=ROOT, env=env, start_new_session=True)
    deadline = time.time() + 60
    while not ((tmp_path / "a").exists() and (tmp_path / "b").exists()):
        assert time.time() < deadline and proc.poll() is None, "the stages never started"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    assert (tmp_path / "a.stopped").exists() and (tmp_path / "b.stopped").exists()


# ---- the demo's stages after SFT -----------------------------------------------------------------


def _finish(job_dir: Path) -> None:
    """A finished job: a merged model and a done.json whose hash matches it."""
    import torch
    from safetensors.torch import save_file

    from recipe.fire_vla.engine.checkpoints import weights
    from recipe.fire_vla.files import atomic_write_json

    model = job_dir / "model"
    model.mkdir(parents=True)
    save_file({"w": torch.arange(4, dtype=torch.float32)}, str(model / "model.safetensors"))
    (model / "config.json").write_text("{}")
    atomic_write_json(job_dir / "done.json", {"final_weights_sha256": weights.dir_weights_hash(model)})


def test_the_demo_trains_grpo_and_the_fire_rounds_from_sft_unless_they_finished(tmp_path):
    from recipe.fire_vla.demo import TRAINING, training_stages
    from recipe.fire_vla.layout import RunLayout

    layout = RunLayout(tmp_path)
    stages = training_stages(layout, 2, ["run_dir=R"])
    assert [(s.title, s.cmd[1:], s.log, s.after) for s in stages] == [
        (
            TRAINING["grpo"],
            ["-m", "recipe.fire_vla", "algorithm=grpo", "run_dir=R"],
            tmp_path / "grpo" / "job.log",
            None,
        ),
        (TRAINING["fire"], ["-m", "recipe.fire_vla.rounds", "run_dir=R"], tmp_path / "fire" / "rounds.log", None),
    ]
    _finish(layout.grpo)
    _finish(layout.fire_round(1))
    assert [s.title for s in training_stages(layout, 2, [])] == [TRAINING["fire"]]  # round 2 is left
    _finish(layout.fire_round(2))
    assert training_stages(layout, 2, []) == []
    (layout.grpo / "model" / "model.safetensors").write_bytes(b"cut")  # a broken model is trained again
    assert [s.title for s in training_stages(layout, 2, [])] == [TRAINING["grpo"]]


def test_the_demo_refuses_a_finished_job_trained_with_other_settings(tmp_path):
    """Issue 46, case 2, for the demo: a finished stage is left out only when these settings train it."""
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.demo import training_stages
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.rounds import round_command
    from recipe.fire_vla.saved_config import save_config

    layout, common = RunLayout(tmp_path), [f"run_dir={tmp_path}"]
    _finish(layout.grpo)
    save_config(as_config(compose_config(["algorithm=grpo", *common])), layout.grpo)
    for k in (1, 2):
        _finish(layout.fire_round(k))
        save_config(as_config(compose_config(round_command(k, 2, common)[3:])), layout.fire_round(k))
    assert training_stages(layout, 2, common) == []
    assert training_stages(layout, 2, [*common, "trainer.logger=[]"]) == []  # watch-only: recorded
    with pytest.raises(ValueError, match=r"grpo: already finished: .*optim\.lr 2e-05 -> 0\.5"):
        training_stages(layout, 2, [*common, "optim.lr=0.5"])
    with pytest.raises(ValueError, match=r"round 1: already finished: .*algorithm\.psd_lambda 0\.1 -> 0\.9"):
        training_stages(layout, 2, [*common, "algorithm.psd_lambda=0.9"])  # not GRPO's: it stays finished


def test_the_demo_evaluates_what_is_missing_and_calibrates_after_the_sft_calibration_records(tmp_path):
    from recipe.fire_vla.demo import CALIBRATE, TRAINING, evaluation_stages
    from recipe.fire_vla.evaluation.records import sidecar
    from recipe.fire_vla.layout import RunLayout

    layout = RunLayout(tmp_path)
    stages = evaluation_stages(layout, ["run_dir=R"])
    assert [s.title for s in stages] == [
        "evaluate sft on calibration",
        CALIBRATE,
        "evaluate sft on evaluation",
        "evaluate grpo on evaluation",
        "evaluate fire on evaluation",
    ]
    assert stages[1].after == "evaluate sft on calibration" and stages[1].cmd[-2:] == ["stage=calibrate", "run_dir=R"]
    # each evaluation waits only for the stage that trains its checkpoint (SFT ran before them all)
    assert [s.after for s in stages[2:]] == [None, TRAINING["grpo"], TRAINING["fire"]]
    assert stages[0].cmd[1:] == [
        "-m",
        "recipe.fire_vla",
        "stage=eval",
        "eval.name=sft",
        "eval.split=calibration",
        "run_dir=R",
    ]
    assert stages[0].log == tmp_path / "eval" / "sft" / "calibration.log"

    for name, split in [("sft", "calibration"), ("grpo", "evaluation")]:
        summary = sidecar(layout.eval_records(name, split), "summary")
        summary.parent.mkdir(parents=True, exist_ok=True)
        summary.write_text("{}")
    left = evaluation_stages(layout, [])
    assert [s.title for s in left] == ["evaluate sft on evaluation", CALIBRATE, "evaluate fire on evaluation"]
    layout.detector.write_text("{}")
    assert CALIBRATE not in [s.title for s in evaluation_stages(layout, [])]


@pytest.mark.parametrize(("cores", "ready", "expected"), [(2, 4, (2, 1)), (16, 4, (4, 4)), (2, 1, (1, None))])
def test_on_a_cpu_the_stages_share_the_cores(monkeypatch, cores, ready, expected):
    from recipe.fire_vla.config import compose_config
    from recipe.fire_vla.demo import stage_width

    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    assert stage_width(compose_config(["trainer.device=cpu"]), ready) == expected


def test_on_a_gpu_the_stages_run_one_at_a_time(monkeypatch):
    from recipe.fire_vla.config import compose_config
    from recipe.fire_vla.demo import stage_width
    from recipe.fire_vla.engine.workers import dist

    monkeypatch.setattr(dist, "resolve_device", lambda name: "cuda")
    assert stage_width(compose_config([]), 5) == (1, None)


def test_the_read_stages_and_the_round_controller_start_without_transformers():
    """calibrate, report and the round controller read files: the ~4 s of importing transformers
    (the models, the sampler, the checkpoint writer) is not theirs to pay."""
    code = (
        "import sys, recipe.fire_vla.__main__, recipe.fire_vla.evaluation.calibrate, "
        "recipe.fire_vla.evaluation.report, recipe.fire_vla.rounds; "
        "print(sorted(m for m in ('transformers', 'ray') if m in sys.modules))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _gone(pid: int) -> bool:
    """The process ended (gone, or a zombie waiting for whoever adopted it to reap it)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.parametrize("how", ["run_child", "run_children"])
def test_a_sigkilled_controller_takes_its_running_stage_with_it(tmp_path, how):
    """Issue 46, case 7: SIGKILL cannot be passed on, so each stage is started to get SIGTERM when
    its controller dies (a round job then stops as on Ctrl-C): none runs on without rounds.json."""
    pid_file = tmp_path / "stage.pid"
    stage = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    call = (
        f"S.run_child([sys.executable, '-c', {stage!r}])"
        if how == "run_child"
        else f"S.run_children([S.Child('s', [sys.executable, '-c', {stage!r}], Path({str(tmp_path / 's.log')!r}))], 1)"
    )
    controller = subprocess.Popen(
        [sys.executable, "-c", f"import sys; from pathlib import Path; import recipe.fire_vla.signals as S; {call}"],
        cwd=os.getcwd(),
    )
    deadline = time.monotonic() + 60
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    stage_pid = int(pid_file.read_text())
    controller.kill()
    controller.wait(timeout=30)
    while not _gone(stage_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(stage_pid)
