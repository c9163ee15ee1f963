"""trainer.logger's trackers, each with its real library, offline: what each one holds, read back from
its own files, equals metrics.jsonl. wandb and MLflow come with the `trackers` extra; `make
test-trackers` installs it and sets FIRE_VLA_REQUIRE_TRACKERS=1, under which a missing library
fails these tests instead of skipping them."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import struct
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

from recipe.fire_vla.config import JobConfig
from recipe.fire_vla.engine.training.tracking import MetricsLog, TrackerRun, scalars
from recipe.fire_vla.files import read_jsonl
from recipe.fire_vla.saved_config import _flat

REQUIRED = os.environ.get("FIRE_VLA_REQUIRE_TRACKERS") == "1"
ALL = ["console", "tensorboard", "wandb", "mlflow"]

# what a FIRE-VLA update logs: ints, floats, a bool, a non-finite value (null in the JSON) and lists
UPDATES = [
    {
        "reward_mean": 0.1 * (k + 1) / 3,
        "valid_fraction": 0.75,
        "routed_groups": k,
        "psd_loss": 1e-9 * k,
        "grad_norm": 12345.678 + k,
        "lr": 5e-7,
        "mean_l2": math.nan if k == 1 else 2.5 - k,
        "any_routed": k > 0,
        "prompt_ids": ["s1", "s2"],
        "routed_reward_mean": [0.1],
    }
    for k in range(4)
]


def need(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        message = f"{module} is not installed (pip install -e '.[trackers]'; make test-trackers)"
        pytest.fail(message) if REQUIRED else pytest.skip(message)


def wandb_teardown() -> None:
    """End wandb's process-wide session (its service, and the settings it read from the environment
    at the first run), so that each test's runs read that test's environment."""
    if "wandb" in sys.modules:
        sys.modules["wandb"].teardown()


@pytest.fixture
def homes(tmp_path, monkeypatch):
    """The trackers' own settings, caches and ids under tmp_path; their modes and stores left to
    the code's defaults, as on a machine where the user set none."""
    wandb_teardown()
    for var in ("WANDB_MODE", "WANDB_DIR", "WANDB_ERROR_REPORTING", "MLFLOW_TRACKING_URI", "MLFLOW_DISABLE_TELEMETRY"):
        monkeypatch.delenv(var, raising=False)
    home = tmp_path / "home"
    for var, sub in (
        ("HOME", ""),
        ("XDG_CONFIG_HOME", ".config"),
        ("XDG_CACHE_HOME", ".cache"),
        ("WANDB_CONFIG_DIR", "wandb/config"),
        ("WANDB_CACHE_DIR", "wandb/cache"),
        ("WANDB_DATA_DIR", "wandb/data"),
        ("WANDB_ARTIFACT_DIR", "wandb/artifacts"),
    ):
        (home / sub).mkdir(parents=True, exist_ok=True)
        monkeypatch.setenv(var, str(home / sub))
    yield home
    wandb_teardown()


def expected(job: Path, step_key: str = "update") -> dict[int, dict]:
    """metrics.jsonl's finite numbers, step by step: what every tracker must hold."""
    return {row.pop(step_key): scalars(row) for row in read_jsonl(job / "metrics.jsonl", null_as_nan=True)}


def tensorboard_values(job: Path) -> dict[int, dict]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(job / "tensorboard"))
    events.Reload()
    out: dict[int, dict] = {}
    for tag in events.Tags()["scalars"]:
        for event in events.Scalars(tag):
            out.setdefault(event.step, {})[tag] = event.value
    return out


def wandb_records(run_file: Path) -> list:
    """The records of wandb's run file (``run-<id>.wandb``), parsed with wandb's own protobuf. The
    file: a 7-byte header (``:W&B``, magic, version), then records in 32 KiB blocks, each chunk
    behind a 7-byte head (CRC-32C, little-endian length, type: 1 whole, 2 first, 3 middle, 4 last);
    a block's tail shorter than a head is zero padding."""
    from wandb.proto import wandb_internal_pb2

    data, block = run_file.read_bytes(), 32 * 1024
    assert data[:4] == b":W&B", f"{run_file} is not a wandb run file"
    records, pos, pending = [], 7, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:
            pos += block - pos % block
            continue
        length, kind = struct.unpack_from("<HB", data, pos + 4)
        pending += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            records.append(record)
            pending = b""
    return records


def wandb_values(records: list) -> dict[int, dict]:
    out: dict[int, dict] = {}
    for record in records:
        if record.WhichOneof("record_type") == "history":
            items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            out[record.history.step.num] = {k: v for k, v in items.items() if not k.startswith("_")}
    return out


def wandb_config(records: list) -> dict:
    """The config the run started with (its run record) and any later config updates."""
    items = {}
    for record in records:
        kind = record.WhichOneof("record_type")
        if kind in ("run", "config"):
            updates = record.run.config.update if kind == "run" else record.config.update
            items.update({item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in updates})
    return {k: v for k, v in items.items() if not k.startswith("_")}


def the_wandb_run(job: Path) -> Path:
    runs = sorted((job / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1, f"expected one offline wandb run under {job / 'wandb'}, found {runs}"
    return runs[0]


def mlflow_run(store: Path, project: str, name: str):
    """(the MLflow run named ``name``, its metric history by step), from the SQLite store itself."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{store}")
    experiment = client.get_experiment_by_name(project)
    runs = client.search_runs([experiment.experiment_id], filter_string=f"attributes.run_name = '{name}'")
    assert len(runs) == 1, runs
    run = runs[0]
    out: dict[int, dict] = {}
    for key in run.data.metrics:
        for metric in client.get_metric_history(run.info.run_id, key):
            out.setdefault(metric.step, {})[key] = metric.value
    return run, out


def test_each_tracker_holds_what_metrics_jsonl_holds(tmp_path, homes):
    need("wandb")
    need("mlflow")
    cfg = JobConfig()
    job = tmp_path / "run" / "fire" / "round1"
    job.mkdir(parents=True)
    run = TrackerRun("fire_vla", "run", "fire/round1", (tmp_path / "run").resolve(), asdict(cfg))
    log = MetricsLog(job, ALL, run)
    for step, metrics in enumerate(UPDATES):
        log.write(step, metrics)
    log.close()
    want = expected(job)
    assert sorted(want) == [0, 1, 2, 3] and "mean_l2" not in want[1] and want[2]["any_routed"] is True
    assert "prompt_ids" not in want[0]

    board = tensorboard_values(job)  # float32 on disk
    assert board.keys() == want.keys()
    for step, values in want.items():
        assert board[step] == pytest.approx({k: float(v) for k, v in values.items()}, rel=1e-6, abs=1e-12)

    records = wandb_records(the_wandb_run(job))  # offline by default: nothing left the machine
    assert wandb_values(records) == want
    assert wandb_config(records) == asdict(cfg)
    run_record = next(r.run for r in records if r.WhichOneof("record_type") == "run")
    assert (run_record.project, run_record.run_group, run_record.display_name) == ("fire_vla", "run", "run/fire/round1")

    mlflow, history = mlflow_run(tmp_path / "run" / "mlflow.db", "fire_vla", "run/fire/round1")  # RUN/mlflow.db
    assert history == want
    assert mlflow.info.status == "FINISHED"
    assert mlflow.data.params == {key: json.dumps(value) for key, value in _flat(asdict(cfg)).items()}


def test_the_users_own_tracker_settings_win(tmp_path, homes, monkeypatch):
    """WANDB_MODE and MLFLOW_TRACKING_URI, the libraries' own variables, override the defaults."""
    need("wandb")
    need("mlflow")
    monkeypatch.setenv("WANDB_MODE", "disabled")
    store = tmp_path / "elsewhere.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}")
    job = tmp_path / "run" / "sft"
    job.mkdir(parents=True)
    log = MetricsLog(job, ["wandb", "mlflow"], TrackerRun("mine", "exp", "sft", (tmp_path / "run").resolve()), "step")
    log.write(0, {"loss": 2.0})
    log.close()
    assert not (job / "wandb").exists() or not list((job / "wandb").glob("offline-run-*"))
    assert not (tmp_path / "run" / "mlflow.db").exists()
    assert mlflow_run(store, "mine", "exp/sft")[1] == {0: {"loss": 2.0}}


def test_an_sft_job_logs_to_every_tracker(tmp_path, homes):
    """The config reaches the trackers: an SFT stage with trainer.logger naming all four."""
    need("wandb")
    need("mlflow")
    from recipe.fire_vla.__main__ import run_command

    run = tmp_path / "run"
    run_command(
        [
            "stage=sft",
            "preset=smoke",
            f"run_dir={run}",
            "trainer.logger=[console,tensorboard,wandb,mlflow]",
            "trainer.experiment_name=smoke",
        ]
    )
    job = run / "sft"
    want = expected(job, "step")
    assert sorted(want) == [0, 1, 2] and set(want[0]) == {"loss", "grad_norm", "lr", "tokens", "time_s"}
    assert tensorboard_values(job).keys() == want.keys()
    records = wandb_records(the_wandb_run(job))
    assert wandb_values(records) == want
    assert wandb_config(records)["trainer"]["logger"] == ALL
    mlflow, history = mlflow_run(run / "mlflow.db", "fire_vla", "smoke/sft")
    assert history == want and mlflow.data.params["stage"] == '"sft"'
