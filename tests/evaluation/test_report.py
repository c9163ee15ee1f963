"""Report on hand-made records: tables with hand-computed rows, qualitative selection, figures.

Records: 12 samples in 4 scenes (A: s00-s02, B: s03-s05, C: s06-s08, D: s09-s11), G=4, ground
truth on a straight line ``gt_t = (2t, 0)``, t = 1..6. Every candidate is the ground truth shifted
sideways by an offset ``o``, so each waypoint error is ``|o|``, its Avg. L2 is ``|o|`` and its
reward is ``1 / (1 + o^2)``. ``None`` is an invalid answer (fallback: all-zero waypoints, so its
errors are ``|gt_t| = 2, 4, ..., 12`` and its Avg. L2 is 7).
"""

import json
from pathlib import Path

import numpy as np
import pytest
from engine_utils import run_view
from PIL import Image

from fire_plugin.router import FrozenDetector
from recipe.fire_vla.__main__ import run_command
from recipe.fire_vla.data.records import DrivingSample, write_records
from recipe.fire_vla.evaluation import report as R
from recipe.fire_vla.evaluation.calibrate import CalibrationOverlapError
from recipe.fire_vla.evaluation.qualitative import QualitativeCriteria

GT = np.stack([2.0 * np.arange(1, 7), np.zeros(6)], axis=-1)
IDS = [f"s{i:02d}" for i in range(12)]
SCENES = [c for c in "ABCD" for _ in range(3)]
NAMES = ("Common SFT", "Standard GRPO", "FIRE-VLA")

# group offsets per method (default 0.5 m everywhere)
GROUP = {
    "sft": {3: [1.5] * 4, 4: [1.5] * 4},  # SFT-persistent: s03, s04
    "grpo": {
        0: [2.0] * 4,  # (a) degradation vs SFT 0.5
        3: [1.5] * 4,  # (b) persistent under GRPO
        6: [0.2, 0.2, 3.0, 3.0],  # (c) large within-sample std
        10: [0.5, 0.5, 0.5, 30.0],
    },  # a catastrophic candidate (> 10 m)
    "fire": {
        0: [0.6] * 4,
        4: [1.5] * 4,
        6: [0.4, 0.6, 0.4, 0.6],
        9: [1.2] * 4,  # (d) GRPO clearly better
        11: [0.5, 0.5, 0.5, None],
    },  # one invalid candidate
}
SINGLE = {"sft": 0.2, "grpo": 0.3, "fire": 0.4}  # single-sample offsets; GRPO's s00 answer invalid
DETECTOR = FrozenDetector(0.5, 0.05, 0.5)  # persistent: reward mean <= 0.5, std <= 0.05


def _cand(offset):
    if offset is None:
        return {
            "text": "no answer",
            "finished": False,
            "num_tokens": 3,
            "waypoints": None,
            "valid": False,
            "reward": 0.0,
            "l2": np.linalg.norm(GT, axis=-1).tolist(),
            "avg_l2": 7.0,
        }
    return {
        "text": "<answer>...</answer>",
        "finished": True,
        "num_tokens": 9,
        "waypoints": (GT + [0.0, offset]).tolist(),
        "valid": True,
        "reward": 1.0 / (1.0 + offset**2),
        "l2": [abs(offset)] * 6,
        "avg_l2": abs(offset),
    }


def _write_method(path, key, order=None):
    rows = []
    for i in order or range(12):
        single = None if (key == "grpo" and i == 0) else SINGLE[key]
        rows.append(
            {
                "index": i,
                "sample_id": IDS[i],
                "scene_id": SCENES[i],
                "gt": GT.tolist(),
                "single": _cand(single),
                "group": [_cand(o) for o in GROUP[key].get(i, [0.5] * 4)],
            }
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    for key in ("sft", "grpo", "fire"):
        _write_method(root / "eval" / key / "evaluation.jsonl", key)
    info = {**DETECTOR.to_dict(), "calibration_scenes": ["Z1", "Z2"], "samples": 8, "eligible_samples": 8}
    (root / "eval" / "detector.json").write_text(json.dumps(info))
    history = [{"t": -0.5, "x": -1.0, "y": 0.0}, {"t": 0.0, "x": 0.0, "y": 0.0}]
    samples = [
        DrivingSample(sid, scene, Image.new("RGB", (56, 56), (20 * i, 90, 160)), history, GT)
        for i, (sid, scene) in enumerate(zip(IDS, SCENES))
    ]
    write_records(samples, str(root / "data" / "records.jsonl"))
    result = R.write_report(run_view(root, "eval.n_boot=200", "eval.seed=0"))
    return root, result


def _row(md: str, start: str) -> str:
    return next(line for line in md.splitlines() if line.startswith(start))


def test_report_files_and_every_table(run):
    root, result = run
    md = result["markdown"].read_text()
    for label in (
        "tab:nominal",
        "tab:stochastic",
        "tab:all_models",
        "tab:clustered",
        "tab:robustness",
        "tab:distribution",
        "tab:winsorized",
        "tab:correlation",
        "tab:recovery",
        "tab:validity",
    ):
        assert f"**{label}**" in md, label
    for text in (
        "Metric conventions",
        "all-zero waypoints (the ego stays put)",
        "mean_max = 0.5000000000",
        "never recalibrated",
        "(checked)",
        "cum. L2@1s",
        "200 replicates",
    ):
        assert text in md, text
    page = result["html"].read_text()
    assert page.count("data:image/png;base64,") == 2 and "<table>" in page
    assert {p.name for p in result["figures"]} == {"candidate_errors.png", "qualitative_bev.png"}
    for png in result["figures"]:
        with Image.open(png) as im:
            assert im.size[0] > 500
    tables = json.loads(result["tables"].read_text())["tables"]
    assert tables["tab:clustered"]["values"][0]["metric"] == "Single-sample Avg. L2"


def test_hand_computed_rows(run):
    md = run[1]["markdown"].read_text()
    # GRPO single-sample: 11 answers 0.3 m off + s00 invalid -> fallback errors |gt_t| = 2, 4, ..., 12.
    #   reward  = 11 / 1.09 / 12                 = 0.8410
    #   L2@1s   = (11 * 0.3 + 4) / 12   (t=1.0 s waypoint, gt 4 m)  = 0.6083
    #   L2@2s   = (3.3 + 8) / 12                 = 0.9417
    #   L2@3s   = (3.3 + 12) / 12                = 1.2750
    #   Avg. L2 = (3.3 + 7) / 12                 = 0.8583
    assert "| Standard GRPO | 0.8410 | 0.6083 | 0.9417 | 1.2750 | 0.8583 | 1/12 (8.33%) |" in md
    # FIRE single-sample: every answer 0.4 m off -> reward 1 / 1.16 = 0.8621, all L2 0.4
    assert "| FIRE-VLA | 0.8621 | 0.4000 | 0.4000 | 0.4000 | 0.4000 | 0/12 (0.00%) |" in md
    # G=4 (tab:stochastic). Avg. L2: FIRE = (8 * 0.5 + 0.6 + 1.5 + 1.2 + (1.5 + 7) / 4) / 12 = 0.7854
    #                                 GRPO = (8 * 0.5 + 2 + 1.5 + 1.6 + 31.5 / 4) / 12 = 1.4146
    # GRPO reward = (8 * 0.8 + 0.2 + 1/3.25 + (2/1.04 + 2/10)/4 + (3 * 0.8 + 1/901)/4) / 12 = 0.6699
    # persistent (mean <= 0.5, std <= 0.05, valid >= 0.5): GRPO s00 (r 0.2), s03 (r 1/3.25);
    # FIRE s04, s09 (r 1/2.44); any > 10 m: GRPO s10; invalid G candidates: FIRE 1 of 48
    assert "| Standard GRPO | 0.6699 | 1.4146 | 2/12 (16.67%) | 1/12 (8.33%) | 0/48 (0.00%) |" in md
    assert _row(md, "| G=4 | FIRE-VLA |").split(" | ")[2:4] == ["0.7043", "0.7854"]
    # (tab:all_models) FIRE L2@1s: s11's invalid candidate is 4 m off at 1 s -> (1.5 + 4) / 4 = 1.375;
    # (8 * 0.5 + 0.6 + 1.5 + 1.2 + 1.375) / 12 = 0.7229
    assert _row(md, "| G=4 | FIRE-VLA |").split(" | ")[4] == "0.7229"
    # paired delta FIRE - GRPO of G=4 Avg. L2: 0.785417 - 1.414583 = -0.6292
    assert _row(md, "| G=4 Avg. L2 |").split(" | ")[1] == "-0.6292"
    # rate rows in pp: any > 10 m 0 - 1/12 = -8.33 pp; persistent 2/12 - 2/12 = +0.00 pp
    assert _row(md, "| Any >10m rate |").split(" | ")[1] == "-8.33 pp"
    assert _row(md, "| Current persistent rate |").split(" | ")[1] == "+0.00 pp"
    # recovery of the SFT-persistent set {s03, s04}: GRPO recovers s04, FIRE recovers s03
    assert "| Standard GRPO | 2/12 (16.67%) | 1/2 (50.00%) | 1/2 (50.00%) |" in md
    # tab:robustness, GRPO's 48 sorted candidate Avg. L2: ..., 2 (x4), 3, 3, 30.
    #   P95 at position 0.95 * 47 = 44.65: 2 + 0.65 * (3 - 2) = 2.65 -> CVaR95 = mean(3, 3, 30) = 12
    #   P99 at 46.53: 3 + 0.53 * 27 = 17.31 -> CVaR99 = 30
    #   worst-of-4 = (8 * 0.5 + 2 + 1.5 + 3 + 30) / 12 = 3.375
    #   intra-std = (std(0.2, 0.2, 3, 3) = 1.4 + std(0.5, 0.5, 0.5, 30) = 12.7739) / 12 = 1.1812
    assert "| Standard GRPO | 12.0000 | 30.0000 | 3.3750 | 1.1812 | 1/12 (8.33%) |" in md
    assert "| Standard GRPO | 48 | 1.4146 | 0.5000 | 2.0000 | 2.6500 | 17.3100 |" in md


def test_absurd_answers_count_as_invalid_and_the_report_completes(run, tmp_path):
    # FIRE lines as the evaluator wrote them before the coordinate bound: "valid" answers with
    # absurd waypoints (s05 single: 1e154 -> the squared error overflows; s02 group: 1e200)
    root, _ = run
    paths = {k: root / "eval" / k / "evaluation.jsonl" for k in ("sft", "grpo")}
    rows = [json.loads(line) for line in (root / "eval" / "fire" / "evaluation.jsonl").read_text().splitlines()]
    inf = float("inf")
    rows[5]["single"] = {**_cand(0.4), "waypoints": [[1e154, 1e154]] * 6, "reward": 0.0, "l2": [inf] * 6, "avg_l2": inf}
    rows[2]["group"][0] = {**_cand(0.5), "waypoints": [[1e200, 0.0]] * 6, "reward": 0.0, "l2": [inf] * 6, "avg_l2": inf}
    paths["fire"] = tmp_path / "fire.jsonl"
    paths["fire"].write_text("".join(json.dumps(r) + "\n" for r in rows))
    result = R.write_report(
        run_view(tmp_path, "eval.n_boot=10"),
        **paths,
        detector=root / "eval" / "detector.json",
        out_dir=tmp_path / "out",
    )
    md = result["markdown"].read_text()
    # FIRE single: 11 answers 0.4 m off + s05 invalid (fallback errors 2, 4, ..., 12):
    #   reward 11 / 1.16 / 12 = 0.7902; L2@1s (4.4 + 4) / 12 = 0.7000; L2@2s 12.4 / 12 = 1.0333;
    #   L2@3s 16.4 / 12 = 1.3667; Avg. L2 (4.4 + 7) / 12 = 0.9500
    assert "| FIRE-VLA | 0.7902 | 0.7000 | 1.0333 | 1.3667 | 0.9500 | 1/12 (8.33%) |" in md
    # tab:validity: s05's single answer; G=4 s11's invalid candidate and s02's absurd one
    assert "| FIRE-VLA | 1/12 (8.33%) | 2/48 (4.17%) | 2/12 (16.67%) |" in md


def test_qualitative_protocol_picks_and_distinct_scenes(run):
    picks = json.loads(run[1]["tables"].read_text())["qualitative"]
    # (a) s00 (gap 1.5, FIRE 0.1 from SFT; s06 also qualifies with a lower score 1.1),
    # (b) s03 (GRPO persistent, FIRE not; s00 scores higher but its scene A is taken),
    # (c) s06 (std 1.4 -> 0.1), (d) s04 scores 1.0 but scene B is taken -> s09 (FIRE 1.2 vs 0.5)
    assert [(p["key"], p["sample_id"]) for p in picks] == [("a", "s00"), ("b", "s03"), ("c", "s06"), ("d", "s09")]
    assert [p["score"] for p in picks] == pytest.approx([1.4, 1.0, 1.3, 0.7])


def test_missing_category_is_reported_without_panel(run, tmp_path):
    root, _ = run
    result = R.write_report(
        run_view(root, "eval.n_boot=50"), out_dir=tmp_path / "rep", criteria=QualitativeCriteria(std_min=100.0)
    )
    md = result["markdown"].read_text()
    assert "(c) Non-catastrophic stochastic instability" in md
    assert "no eligible sample (no panel)" in _row(md, "- (c)")
    picks = json.loads(result["tables"].read_text())["qualitative"]
    assert picks[2]["index"] is None and picks[3]["sample_id"] == "s09"


def test_front_images_come_from_the_runs_dataset(run, tmp_path, monkeypatch):
    """A nuScenes-style run keeps records outside the run dir and images under the dataroot
    (data.root / data.image_root in RUN/sft/config.json); the BEV panel must still get them."""
    import shutil

    root, _ = run
    other = tmp_path / "run"
    shutil.copytree(root / "eval", other / "eval")
    dataset, dataroot = tmp_path / "converted", tmp_path / "dataroot"
    samples = [
        DrivingSample(sid, scene, Image.new("RGB", (56, 56), (9, 9, 9)), [{"t": 0.0, "x": 0.0, "y": 0.0}], GT)
        for sid, scene in zip(IDS, SCENES)
    ]
    write_records(samples, str(dataset / "records.jsonl"), str(dataroot))
    (other / "sft").mkdir()
    (other / "sft" / "config.json").write_text(
        json.dumps({"data": {"root": str(dataset), "image_root": str(dataroot)}})
    )
    seen = {}

    def spy(data, selections, images, out_png):
        seen.update(images)
        return False

    monkeypatch.setattr(R, "bev_figure", spy)
    R.write_report(run_view(other, "eval.n_boot=10"))
    assert sorted(seen) == IDS and all(Path(seen[i]).parent == dataroot / "images" for i in IDS)
    # checkpoints trained elsewhere: no run config, the dataset named on the command line
    (other / "sft" / "config.json").unlink()
    seen.clear()
    run_command(
        ["stage=report", f"run_dir={other}", f"data.root={dataset}", f"data.image_root={dataroot}", "eval.n_boot=10"]
    )
    assert sorted(seen) == IDS and all(Path(seen[i]).parent == dataroot / "images" for i in IDS)


def test_report_refuses_misaligned_or_overlapping_inputs(run, tmp_path):
    root, _ = run
    shuffled = _write_method(tmp_path / "fire.jsonl", "fire", order=[1, 0, *range(2, 12)])
    with pytest.raises(ValueError, match="same ordered samples"):
        R.write_report(run_view(root, "eval.n_boot=10"), fire=shuffled, out_dir=tmp_path / "x")
    bad = tmp_path / "detector.json"
    bad.write_text(json.dumps({**DETECTOR.to_dict(), "calibration_scenes": ["B"]}))
    with pytest.raises(CalibrationOverlapError, match="'B'"):
        R.write_report(run_view(root, "eval.n_boot=10"), detector=bad, out_dir=tmp_path / "x")
    with pytest.raises(FileNotFoundError, match="calibrate"):
        R.write_report(run_view(root, "eval.n_boot=10"), detector=tmp_path / "none.json", out_dir=tmp_path / "x")


def test_sampling_settings_must_match(run, tmp_path):
    root, _ = run
    settings = {
        "single": {"n": 1, "temperature": 0.2, "top_p": 1.0, "max_new_tokens": 16},
        "group": {"n": 4, "temperature": 0.8, "top_p": 1.0, "max_new_tokens": 16},
        "seed": 0,
        "seed_rule": "r",
        "batch_size": 8,
        "max_pixels": None,
        "min_pixels": None,
        "fallback": "zeros",
        "sample_ids_sha256": "h",
        "prompt_builder": "p",
    }
    paths = {}
    for key in ("sft", "grpo", "fire"):
        paths[key] = _write_method(tmp_path / key / "evaluation.jsonl", key)
        (tmp_path / key / "evaluation.config.json").write_text(json.dumps({"settings": settings}))
    result = R.write_report(
        run_view(tmp_path, "eval.n_boot=10"), **paths, detector=root / "eval" / "detector.json", out_dir=tmp_path / "ok"
    )
    assert "G=4 at temperature 0.8" in result["markdown"].read_text()
    hotter = {**settings, "group": {**settings["group"], "temperature": 1.0}}
    (tmp_path / "fire" / "evaluation.config.json").write_text(json.dumps({"settings": hotter}))
    with pytest.raises(ValueError, match="different settings \\(group\\)"):
        R.write_report(
            run_view(tmp_path, "eval.n_boot=10"),
            **paths,
            detector=root / "eval" / "detector.json",
            out_dir=tmp_path / "bad",
        )


def test_training_series_put_the_rounds_on_one_update_axis(tmp_path):
    from recipe.fire_vla.evaluation.curves import training_series

    def log(job, rewards):
        (tmp_path / job).mkdir(parents=True)
        (tmp_path / job / "metrics.jsonl").write_text(
            "".join(
                json.dumps(
                    {
                        "update": i,
                        "reward_mean": r,
                        "valid_fraction": 1.0,
                        "routed_groups": i,
                        "psd_tokens": 3 * i,
                        "psd_loss": 0.01 * i,
                    }
                )
                + "\n"
                for i, r in enumerate(rewards)
            )
        )

    log("grpo", [0.1, 0.2, 0.3, 0.4])
    log("fire/round1", [0.1, 0.2])
    log("fire/round2", [0.3, 0.5])
    series = training_series(tmp_path)
    assert list(series) == ["GRPO", "FIRE-VLA round 1", "FIRE-VLA round 2"]
    assert series["GRPO"]["update"] == [1, 2, 3, 4]
    assert series["FIRE-VLA round 1"]["update"] == [1, 2] and series["FIRE-VLA round 2"]["update"] == [3, 4]
    assert series["FIRE-VLA round 2"]["reward_mean"] == [0.3, 0.5] and series["FIRE-VLA round 2"]["psd_tokens"] == [
        0,
        3,
    ]
    assert training_series(tmp_path / "nothing") == {}


def test_a_stopped_report_leaves_the_previous_set_whole(run, tmp_path, monkeypatch):
    """The report's files are one set: a report stopped while writing (SIGTERM is a KeyboardInterrupt
    here) leaves the previous report.md, report.html, tables.json and figures as they were, and no
    staging dir; the next run replaces the set whole (a figure it no longer draws goes too)."""
    import shutil

    root, _ = run
    shutil.copytree(root, tmp_path / "run")
    view = run_view(tmp_path / "run", "eval.n_boot=50", "eval.seed=0")
    report = tmp_path / "run" / "report"
    before = {p.relative_to(report): p.read_bytes() for p in report.rglob("*") if p.is_file()}
    assert {"report.md", "report.html", "tables.json"} <= {str(p) for p in before}

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt("SIGTERM")

    monkeypatch.setattr(R, "render", stopped)
    with pytest.raises(KeyboardInterrupt):
        R.write_report(view)
    assert {p.relative_to(report): p.read_bytes() for p in report.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in report.parent.iterdir() if p.name.startswith("report")) == ["report"]
    monkeypatch.undo()
    (report / "figures" / "stale.png").write_bytes(b"old")
    R.write_report(view)
    assert not (report / "figures" / "stale.png").exists() and (report / "report.md").exists()


def test_the_mechanism_picture_draws_routed_prompts_with_both_answers(run, tmp_path):
    """Issue 45, item 5: per round, routed prompts' student answers (as their update logged them) and
    the teacher's greedy answer (its probe) beside the truth, in report.html as fig:mechanism."""
    import shutil

    from recipe.fire_vla.evaluation.mechanism_figure import mechanism_examples

    root, _ = run
    other = tmp_path / "run"
    shutil.copytree(root, other, ignore=shutil.ignore_patterns("report"))
    good = "ok <answer>" + ", ".join(f"({2.0 * t:.2f}, 0.00)" for t in range(1, 7)) + "</answer>"
    for k, (sid, later) in enumerate((("s01", "s02"), ("s04", "s05")), start=1):
        job = other / "fire" / f"round{k}"
        job.mkdir(parents=True)
        rows = [
            {
                "update": 0,
                "routed_prompt_ids": [sid],
                "routed_answers": [["none", good, "x", "y"]],
                "routed_rewards": [[0.0, 1.0, 0.0, 0.0]],
            },
            {"update": 1, "routed_prompt_ids": [later], "routed_answers": [[good] * 4], "routed_rewards": [[1.0] * 4]},
        ]
        (job / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        probe = [
            {"sample_id": s, "teacher_answer": good, "teacher_reward": 1.0, "student_reward": 0.25}
            for s in (sid, "s99")
        ]
        summary = {"routed_prompts": 2, "prompts": 2, "sample_ids": [sid, "s99"], "teacher": "greedy, c^T"}
        summary.update(student="mean", teacher_reward=1.0, teacher_valid=1.0, student_reward=0.25)
        (job / "teacher_probe.json").write_text(json.dumps({**summary, "per_prompt": probe}))
    for name in ("rounds.json", "rounds.log"):  # the controller's files beside the rounds
        (other / "fire" / name).write_text("{}")
    examples = mechanism_examples(other)
    assert [(e["round"], e["sample_id"]) for e in examples] == [(1, "s01"), (2, "s04")]  # s99 was never routed
    assert examples[0]["student_rewards"] == [0.0, 1.0, 0.0, 0.0] and examples[0]["teacher_answer"] == good
    result = R.write_report(run_view(other, "eval.n_boot=10"))
    assert other / "report" / "figures" / "mechanism.png" in result["figures"]
    assert "fig:mechanism" in result["markdown"].read_text()
    with Image.open(other / "report" / "figures" / "mechanism.png") as im:
        assert im.size[1] > 400  # two rows
