"""Self-evolution rounds and the matched GRPO baseline, on the seconds-sized `preset=smoke` chain."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from recipe.fire_vla.data.splits import SplitManifest, round_prompts
from recipe.fire_vla.engine.checkpoints import resume, weights

ROOT = Path(__file__).resolve().parents[2]


def _run(args, check=True, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, env=env, check=check, capture_output=True, text=True, **kw
    )


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    run = tmp_path_factory.mktemp("smoke")
    common = ["preset=smoke", f"run_dir={run}"]
    _run(["recipe.fire_vla", "stage=sft", *common])
    _run(["recipe.fire_vla", "algorithm=grpo", *common])
    _run(["recipe.fire_vla.rounds", "rounds=2", *common])
    return run, common


def _done(path: Path) -> dict:
    return json.loads((path / "done.json").read_text())


def test_rounds_chain_and_matched_baseline(chain):
    run, _ = chain
    sft_hash = weights.dir_weights_hash(run / "sft" / "model")
    grpo, r1, r2 = _done(run / "grpo"), _done(run / "fire" / "round1"), _done(run / "fire" / "round2")
    # same initial checkpoint for both methods; round 1's teacher is that checkpoint
    assert grpo["init_weights_sha256"] == r1["init_weights_sha256"] == sft_hash
    assert grpo["teacher_weights_sha256"] is None and r1["teacher_weights_sha256"] == sft_hash
    # round 2 starts from round 1's merged weights and its teacher equals them
    assert r2["init_weights_sha256"] == r2["teacher_weights_sha256"] == r1["final_weights_sha256"]
    assert r1["final_weights_sha256"] != sft_hash
    # matched budgets: same update count and rollout count in total
    assert grpo["updates"] == r1["updates"] + r2["updates"] == 4
    assert grpo["rollouts"] == r1["rollouts"] + r2["rollouts"]
    # disjoint round subsets, each prompt once per round; GRPO uses the union in its own order
    manifest = SplitManifest.load(str(run / "data" / "splits.json"))
    used1 = [p for row in r1["prompt_ids_in_order"] for p in row]
    used2 = [p for row in r2["prompt_ids_in_order"] for p in row]
    assert sorted(used1) == sorted(round_prompts(manifest, 1, 2)) and len(set(used1)) == len(used1)
    assert sorted(used2) == sorted(round_prompts(manifest, 2, 2)) and not set(used1) & set(used2)
    used_grpo = [p for row in grpo["prompt_ids_in_order"] for p in row]
    assert sorted(used_grpo) == sorted(used1 + used2)
    prov = json.loads((run / "fire" / "rounds.json").read_text())
    assert prov["total_updates"] == 4 and len(prov["routed_groups"]) == 2


def test_sft_is_reproducible_from_the_same_inputs(chain, tmp_path):
    """Same data, base model and seed -> bit-identical SFT weights. (Same machine and thread
    count: torch's CPU kernels reduce in a thread-count-dependent order, so OMP_NUM_THREADS=1
    vs 2 gives different, equally valid weights.)"""
    import shutil

    run, _ = chain
    again = tmp_path / "again"
    for part in ("data", "base_model"):
        shutil.copytree(run / part, again / part)
    _run(["recipe.fire_vla", "stage=sft", "preset=smoke", f"run_dir={again}"])
    assert _done(again / "sft")["weights_sha256"] == _done(run / "sft")["weights_sha256"]
    assert weights.dir_weights_hash(again / "sft" / "model") == weights.dir_weights_hash(run / "sft" / "model")


def test_a_rerun_of_a_finished_job_says_so_and_keeps_its_config(chain):
    """Issue 46, case 2: a finished job, round or SFT rerun with a setting that changes it is refused,
    naming each key with both values; settings it does not read (SFT and optim.lr) or that only watch
    it (trainer.logger) are allowed, and recorded beside its config."""
    run, common = chain
    before = {job: (run / job / "config.json").read_text() for job in ("sft", "grpo", "fire/round1")}
    out = _run(["recipe.fire_vla", "algorithm=grpo", *common, "optim.lr=0.5", "trainer.seed=7"], check=False)
    assert out.returncode == 1
    assert re.search(
        r"grpo: already finished: these settings differ from the run it finished .*optim\.lr 0\.001 -> 0\.5, trainer\.seed 42 -> 7.*trainer\.resume=never",
        out.stderr,
    ), out.stderr
    out = _run(["recipe.fire_vla.rounds", "rounds=2", *common, "algorithm.psd_lambda=0.9"], check=False)
    assert out.returncode == 1 and "round 1: already finished" in out.stderr
    assert "algorithm.psd_lambda 0.1 -> 0.9" in out.stderr and "round 1: launching" not in out.stdout
    out = _run(["recipe.fire_vla", "stage=sft", *common, "optim.lr=0.5"])  # not an SFT setting
    assert "sft: already finished" in out.stdout
    out = _run(["recipe.fire_vla", "stage=sft", *common, "sft.lr=0.5"], check=False)
    assert out.returncode == 1 and "sft.lr 1e-05 -> 0.5" in out.stderr
    out = _run(["recipe.fire_vla.rounds", "rounds=2", *common, "trainer.logger=[tensorboard]"])
    assert "round 1: finished, skipped" in out.stdout and "round 2: finished, skipped" in out.stdout
    recorded = json.loads((run / "fire" / "round1" / "resumes.json").read_text())[-1]
    assert recorded == {"finished": True, "changed": {"trainer.logger": [["console", "tensorboard"], ["tensorboard"]]}}
    # a task whose records the run's data cannot satisfy fails before anything is written
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    failed = subprocess.run(
        [sys.executable, "-m", "recipe.fire_vla", "stage=sft", "task=reaching", *common],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert failed.returncode != 0
    assert {job: (run / job / "config.json").read_text() for job in ("sft", "grpo", "fire/round1")} == before


def test_a_finished_sft_trains_again_when_asked_to_start_over(chain, tmp_path):
    import shutil

    run, _ = chain
    again = tmp_path / "again"
    for part in ("data", "base_model", "sft"):
        shutil.copytree(run / part, again / part)
    common = ["stage=sft", "preset=smoke", f"run_dir={again}", "sft.lr=0.5"]
    out = _run(["recipe.fire_vla", *common, "trainer.resume=never"])
    assert "already finished" not in out.stdout
    assert json.loads((again / "sft" / "config.json").read_text())["sft"]["lr"] == 0.5
    assert _done(again / "sft")["weights_sha256"] != _done(run / "sft")["weights_sha256"]


def test_round_start_has_fresh_optimizer_and_scheduler(chain):
    run, _ = chain
    for k in (1, 2):
        first = json.loads((run / "fire" / f"round{k}" / "metrics.jsonl").read_text().splitlines()[0])
        # smoke: warm-up over both updates of a round, so a fresh scheduler starts at lr/2;
        # one carried over from round 1 would be past warm-up (full lr)
        assert first["update"] == 0 and first["lr"] == pytest.approx(0.5e-3)
    # round 2's checkpoints are its own (no optimizer state carried from round 1's directory)
    steps = [s for s, _ in resume.list_checkpoints(run / "fire" / "round2" / "checkpoints")]
    assert steps and max(steps) == 2


def test_killed_controller_resumes_without_repeating_rounds(chain, tmp_path):
    run, common = chain
    # a fresh round 2 in a copy of the run: round 1 finished, round 2 killed mid-way
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("round2", "rounds.json"))
    overrides = ["preset=smoke", f"run_dir={copy}", "rounds=2"]
    r1_mtime = (copy / "fire" / "round1" / "done.json").stat().st_mtime
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "recipe.fire_vla.rounds", *overrides],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    ckpts = copy / "fire" / "round2" / "checkpoints"
    # imported now, not on the poll that first sees a checkpoint (seconds on a busy machine, in which
    # the round could finish before the kill)
    import recipe.fire_vla.engine.checkpoints.dcp_metadata  # noqa: F401

    deadline = time.time() + 120
    while time.time() < deadline and not resume.latest_checkpoint(ckpts):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert resume.latest_checkpoint(ckpts) is not None
    assert not (copy / "fire" / "round2" / "done.json").exists()
    out = _run(["recipe.fire_vla.rounds", *overrides]).stdout
    assert "round 1: finished, skipped" in out
    assert (copy / "fire" / "round1" / "done.json").stat().st_mtime == r1_mtime
    lines = [
        json.loads(line)["update"] for line in (copy / "fire" / "round2" / "metrics.jsonl").read_text().splitlines()
    ]
    assert lines == [0, 1]


def _job(overrides):
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import rl_job
    from recipe.fire_vla.tasks import make_task

    cfg = as_config(compose_config(overrides))
    return rl_job(cfg, RunLayout(cfg.run_dir), make_task(cfg.task))


def test_rl_jobs_start_from_the_run_convention_not_the_base_model(chain, tmp_path):
    """model.path is what SFT starts from; a real-model run's round 2 must still start from round
    1's merged weights (the controller passes the same overrides to every round)."""
    run, common = chain
    real = [*common, "model=qwen2_5_vl_3b", f"model.path={tmp_path / 'base'}"]
    round2 = _job([*real, "algorithm=fire", "+round=2"])
    assert round2.init_path == round2.teacher_path == str(run / "fire" / "round1" / "model")
    assert _job([*real, "algorithm=grpo"]).init_path == str(run / "sft" / "model")
    # init_checkpoint names one job's start (an SFT checkpoint made elsewhere, say); it must be an HF dir
    start = run / "fire" / "round2" / "model"
    for args in (["algorithm=grpo"], ["algorithm=fire", "+round=1"], ["algorithm=fire", "+round=2"]):
        job = _job([*real, *args, f"init_checkpoint={start}"])
        assert job.init_path == str(start) and job.teacher_path in (None, str(start))
    with pytest.raises(FileNotFoundError, match="init_checkpoint: no HF model directory"):
        _job([*common, "algorithm=grpo", f"init_checkpoint={tmp_path}"])


def test_controller_passes_init_checkpoint_to_round_one_only():
    from recipe.fire_vla.rounds import round_command

    user = ["preset=smoke", "rounds=2", "algorithm=grpo", "init_checkpoint=/ckpt/sft", "optim.lr=1e-6"]
    first, second = round_command(1, 2, user), round_command(2, 2, user)
    assert first[-4:] == ["+round=1", "preset=smoke", "init_checkpoint=/ckpt/sft", "optim.lr=1e-6"]
    assert second[-3:] == ["+round=2", "preset=smoke", "optim.lr=1e-6"]
    assert first[3:5] == second[3:5] == ["algorithm=fire", "rounds=2"]


def test_run_config_falls_back_to_the_first_rl_job(tmp_path):
    from dataclasses import asdict

    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.saved_config import run_config
    from recipe.fire_vla.tasks import task_of_run

    assert run_config(tmp_path) == {} and task_of_run(tmp_path).name == "driving"
    (tmp_path / "fire" / "round1").mkdir(parents=True)
    reaching = asdict(as_config(compose_config(["task=reaching"])).task)
    (tmp_path / "fire" / "round1" / "config.json").write_text(json.dumps({"task": reaching, "n": 1}))
    assert run_config(tmp_path)["n"] == 1 and task_of_run(tmp_path).name == "reaching"
    (tmp_path / "grpo").mkdir()
    (tmp_path / "grpo" / "config.json").write_text(json.dumps({"n": 2}))
    assert run_config(tmp_path)["n"] == 2


def test_the_demo_refuses_at_start_a_budget_that_cannot_hold_an_answer(tmp_path):
    """Issue 22, case 8: preset=smoke's 16-token budget used to run SFT, GRPO and both rounds before
    calibration failed (no group with valid_frac >= 0.5); now the demo stops before any training."""
    from recipe.fire_vla.config import compose_config
    from recipe.fire_vla.demo import answer_budget_problem

    run = tmp_path / "run"
    out = _run(["recipe.fire_vla.demo", "preset=smoke", f"run_dir={run}"], check=False)
    assert out.returncode == 1
    assert re.fullmatch(
        r"demo: rollout.max_response_tokens=16 cannot hold an answer: the longest calibration "
        r"answer takes (\d+) tokens .* Pass rollout.max_response_tokens=\1 or more .*",
        out.stderr.strip().splitlines()[-1],
    )
    assert not (run / "sft").exists() and not (run / "grpo").exists()
    assert (
        answer_budget_problem(compose_config(["preset=smoke", f"run_dir={run}", "rollout.max_response_tokens=128"]))
        is None
    )


def _cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline").read().replace("\x00", " ")
    except OSError:
        return ""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_to_the_controller_stops_the_round_job_cleanly(chain, tmp_path, signum):
    """Issue 22, case 6: Ctrl-C or SIGTERM to ``rounds`` (the controller only, as `kill` sends it)
    goes on to the round job, which stops like Ctrl-C (workers and Ray shut down) and exits
    128 + signal; afterwards no process of the job runs and its Ray temp and rendezvous dirs are gone."""
    import glob
    import shutil

    from listening import _descendants

    run, _ = chain
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("round2", "rounds.json", ".*.lock"))
    # the job's own temp dir: another job on the machine cannot add or remove rendezvous dirs in it
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    rendezvous = lambda: set(glob.glob(os.path.join(tmp, "fire-rdzv-*")))  # noqa: E731
    before = rendezvous()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}
    controller = subprocess.Popen(
        [sys.executable, "-m", "recipe.fire_vla.rounds", "preset=smoke", f"run_dir={copy}", "rounds=2"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    ckpts = copy / "fire" / "round2" / "checkpoints"
    # imported now, not on the poll that first sees a checkpoint (seconds on a busy machine, in which
    # the round could finish before the kill)
    import recipe.fire_vla.engine.checkpoints.dcp_metadata  # noqa: F401

    deadline = time.time() + 120
    while time.time() < deadline and not resume.latest_checkpoint(ckpts):
        time.sleep(0.2)
    job = _descendants(controller.pid)
    assert job, "the round job was not running"
    # the job's private Ray temp dir, as its Ray processes were started with it
    ray_dirs = {m for p in job for m in re.findall(r"/tmp/ray[^/\s\x00]+", _cmdline(p))}
    assert ray_dirs
    controller.send_signal(signum)
    _, err = controller.communicate(timeout=180)
    assert controller.returncode == 128 + signum
    assert f"stopped ({signal.Signals(signum).name}): workers and Ray shut down" in err
    deadline = time.time() + 15

    def alive():
        return [
            p
            for p in job
            if os.path.exists(f"/proc/{p}") and open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        ]

    while alive() and time.time() < deadline:
        time.sleep(0.2)
    assert not alive(), f"left running: {[_cmdline(p) for p in alive()]}"
    assert not [d for d in ray_dirs if os.path.exists(d)] and rendezvous() <= before
    assert resume.latest_checkpoint(ckpts) is not None and not (copy / "fire" / "round2" / "done.json").exists()


def test_a_stopped_worker_fails_the_job_naming_it_and_its_stage(chain, tmp_path):
    """Issue 22, case 5: a SIGSTOPped actor rank used to make the driver wait in silence; with
    trainer.worker_timeout_s it fails the job, naming the worker and the stage, and stops the rest."""
    import shutil

    from listening import _descendants

    run, _ = chain
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("grpo", "fire", ".*.lock"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    job = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "recipe.fire_vla",
            "algorithm=grpo",
            "preset=smoke",
            f"run_dir={copy}",
            "trainer.worker_timeout_s=30",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    # stop the actor rank as soon as it exists: a smoke job's few updates end in about a second
    deadline, actor = time.time() + 120, []
    while time.time() < deadline and not actor and job.poll() is None:
        actor = [p for p in _descendants(job.pid) if _cmdline(p).startswith("ray::ActorWorker")]
        time.sleep(0.05)
    assert actor, (
        f"no actor rank found; the job: {job.poll()} {job.communicate()[1][-2000:] if job.poll() is not None else ''}"
    )
    os.kill(actor[0], signal.SIGSTOP)
    try:
        _, err = job.communicate(timeout=120)
    finally:
        for pid in actor:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    assert job.returncode == 1
    last = err.strip().splitlines()[-1]
    assert re.fullmatch(
        r"error: (start-up \(loading the model\)|rollout|update|checkpoint save|merged model save): "
        r"actor rank 0 did not answer "
        r"within trainer.worker_timeout_s=30 s .*",
        last,
    ), last
    assert not (copy / "grpo" / "done.json").exists()


def test_round_2_without_round_1s_model_config_names_the_file(tmp_path):
    """Issue 46, case 7: round 1's merged model dir without its config.json is named as such."""
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import rl_job
    from recipe.fire_vla.tasks import make_task

    cfg = as_config(compose_config(["preset=smoke", f"run_dir={tmp_path}", "+round=2"]))
    layout = RunLayout(tmp_path)
    model = layout.merged(layout.fire_round(1))
    with pytest.raises(FileNotFoundError, match=r"round1/model/config\.json is missing: run round 1"):
        rl_job(cfg, layout, make_task(cfg.task))
    model.mkdir(parents=True)
    (model / "model.safetensors").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"config\.json is missing \(the model dir is there without it\)"):
        rl_job(cfg, layout, make_task(cfg.task))
