"""Eval runner (per-sample JSONL, determinism, resume, fallback) and detector calibration."""

import json

import numpy as np
import pytest
from engine_utils import run_view

from fire_plugin.reward import compute_score
from fire_plugin.router import FrozenDetector
from recipe.fire_vla.__main__ import run_command
from recipe.fire_vla.data import prompts
from recipe.fire_vla.data.records import write_records
from recipe.fire_vla.data.splits import SplitManifest
from recipe.fire_vla.data.synthetic import SyntheticConfig, generate_scenes, scene_samples
from recipe.fire_vla.engine.models.tiny_model import build_tiny_model
from recipe.fire_vla.evaluation import calibrate as C
from recipe.fire_vla.evaluation import evaluate as E
from recipe.fire_vla.evaluation import records as R
from recipe.fire_vla.layout import RunLayout

GT = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0], [6.0, 0.0]])
CANDIDATE_KEYS = {"text", "finished", "num_tokens", "waypoints", "valid", "reward", "l2", "avg_l2"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    samples = generate_scenes(2, seed=0, cfg=SyntheticConfig(samples_per_scene=3, image_size=56))
    path = build_tiny_model(
        tmp_path_factory.mktemp("tiny") / "m",
        prompts.text_corpus(samples),
        vocab_size=512,
        max_pixels=56 * 56,
        min_pixels=28 * 28,
    )
    return path, samples


def _run(tiny, out, samples=None, *overrides):
    """One evaluation of the tiny model, sampled as a run with ``overrides`` on the demo's defaults."""
    path, all_samples = tiny
    view = run_view(out.parent, "rollout.max_response_tokens=6", "eval.batch_size=4", "eval.seed=0", *overrides)
    return E.evaluate_checkpoint(view, path, all_samples if samples is None else samples, out)


# --- scoring one response (hand-computed) ---------------------------------------------------


def test_score_candidate_valid_invalid_truncated():
    text = "ok <answer>(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 3)</answer>"
    c = E.score_candidate(text, GT, np.zeros((6, 2)), compute_score, finished=True, num_tokens=7)
    assert set(c) == CANDIDATE_KEYS and c["valid"] and c["num_tokens"] == 7
    assert c["l2"] == [0, 0, 0, 0, 0, 3.0]
    assert c["avg_l2"] == pytest.approx(0.5)  # 3 / 6
    assert c["reward"] == pytest.approx(0.4)  # 1 / (1 + 9/6)
    for bad in (
        "<answer>(1, 0), (2, 0)</answer>",  # 2 pairs, not 6
        "<answer>(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)",
    ):  # truncated: no closing tag
        c = E.score_candidate(bad, GT, np.zeros((6, 2)), compute_score, finished=False)
        # kept: reward 0, no waypoints, L2 from the all-zero fallback = |gt_t| = 1..6, mean 3.5
        assert not c["valid"] and c["waypoints"] is None and c["reward"] == 0.0
        assert c["l2"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and c["avg_l2"] == pytest.approx(3.5)
    # an explicit fallback trajectory (all at x=1): errors 0..5, mean 2.5
    c = E.score_candidate("no answer", GT, np.tile([1.0, 0.0], (6, 1)), compute_score)
    assert c["avg_l2"] == pytest.approx(2.5)


@pytest.mark.parametrize("value", ["1e200, 0", "1e154, 1e154"])
def test_score_candidate_absurd_answer_is_invalid(value):
    # finite literals whose error overflows (or is absurd): invalid, reward 0, fallback L2
    text = "<answer>" + ", ".join([f"({value})"] * 6) + "</answer>"
    c = E.score_candidate(text, GT, np.zeros((6, 2)), compute_score)
    assert not c["valid"] and c["waypoints"] is None and c["reward"] == 0.0
    assert c["l2"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] and c["avg_l2"] == pytest.approx(3.5)
    assert E.summarize([{"single": c, "group": [c, c]}])["group"]["invalid"] == 2


def test_derive_seed_depends_on_seed_batch_mode_only():
    s = E.derive_seed(0, 0, "single")
    assert s == E.derive_seed(0, 0, "single")
    assert len({s, E.derive_seed(0, 0, "group"), E.derive_seed(0, 1, "single"), E.derive_seed(1, 0, "single")}) == 4
    with pytest.raises(ValueError):
        E.derive_seed(0, 0, "beam")


# --- the runner on the tiny model -----------------------------------------------------------


def test_jsonl_schema_fallback_and_determinism(tiny, tmp_path):
    _, samples = tiny
    summary = _run(tiny, tmp_path / "a" / "evaluation.jsonl")
    rows = E.read_jsonl(tmp_path / "a" / "evaluation.jsonl")
    assert [r["sample_id"] for r in rows] == [s.sample_id for s in samples]  # same ordered samples
    assert [r["index"] for r in rows] == list(range(6))
    n_invalid = 0
    for row, sample in zip(rows, samples):
        assert row["scene_id"] == sample.scene_id and np.allclose(row["gt"], sample.future)
        assert len(row["group"]) == 4
        for c in [row["single"], *row["group"]]:
            assert set(c) == CANDIDATE_KEYS and len(c["l2"]) == 6 and 1 <= c["num_tokens"] <= 6
            if not c["valid"]:  # a random model: (almost) every answer is invalid, and none is dropped
                n_invalid += 1
                assert c["waypoints"] is None and c["reward"] == 0.0
                np.testing.assert_allclose(c["l2"], np.linalg.norm(sample.future, axis=-1))  # zero fallback
    assert n_invalid > 0
    assert summary["samples"] == 6 and summary["group"]["candidates"] == 24
    assert summary["single"]["invalid"] + summary["group"]["invalid"] == n_invalid
    settings = json.loads((tmp_path / "a" / "evaluation.config.json").read_text())["settings"]
    # what generate() used, every knob (the tiny tokenizer: <|im_end|> 2, <|endoftext|> 0, vision 9-13)
    assert settings["single"] == {
        "n": 1,
        "do_sample": True,
        "temperature": 0.2,
        "top_p": 1.0,
        "top_k": 0,
        "repetition_penalty": 1.0,
        "max_new_tokens": 6,
        "eos_token_id": [2, 0],
        "pad_token_id": 0,
        "suppress_tokens": [9, 10, 11, 12, 13],
    }
    assert settings["group"]["n"] == 4 and settings["group"]["temperature"] == 0.8
    assert settings["fallback"] == "zeros" and settings["batch_size"] == 4
    assert (tmp_path / "a" / "evaluation.summary.json").exists()
    # the same checkpoint, samples and seed give byte-identical records; another seed does not
    _run(tiny, tmp_path / "b" / "evaluation.jsonl")
    first = (tmp_path / "a" / "evaluation.jsonl").read_bytes()
    assert (tmp_path / "b" / "evaluation.jsonl").read_bytes() == first
    _run(tiny, tmp_path / "c" / "evaluation.jsonl", samples[:4], "eval.seed=1")
    texts = lambda rows: [[c["text"] for c in [r["single"], *r["group"]]] for r in rows]  # noqa: E731
    assert texts(E.read_jsonl(tmp_path / "c" / "evaluation.jsonl")) != texts(rows[:4])
    # resume: an interrupted run kept batch 0 (4 samples) and half a line; rerun finishes identically
    out = tmp_path / "b" / "evaluation.jsonl"
    lines = first.decode().splitlines(keepends=True)
    (tmp_path / "b" / "evaluation.jsonl.partial").write_text("".join(lines[:4]) + lines[4][:30])
    out.unlink()
    summary = _run(tiny, out)
    assert summary["resumed_samples"] == 4 and out.read_bytes() == first
    assert not (tmp_path / "b" / "evaluation.jsonl.partial").exists()


def test_evaluate_bad_input(tiny, tmp_path):
    with pytest.raises(ValueError, match="no samples"):
        E.evaluate_checkpoint(run_view(tmp_path), tiny[0], [], tmp_path / "x.jsonl")


def test_a_second_evaluation_of_one_file_fails_at_once(tiny, tmp_path):
    """Two evaluations writing one file: the second stops before it touches it, naming the first."""
    from recipe.fire_vla.files import JobLockedError, job_lock

    out = tmp_path / "eval" / "sft" / "evaluation.jsonl"
    with job_lock(out, "evaluation of another checkpoint"):
        with pytest.raises(JobLockedError, match=r"evaluation.jsonl: another evaluation of .* is running on it"):
            _run(tiny, out)
    assert not out.exists() and not out.with_name("evaluation.jsonl.partial").exists()
    _run(tiny, out, tiny[1][:2], "rollout.eval_group_size=2")  # free again
    assert len(E.read_jsonl(out)) == 2


def _ids(samples):
    return [s.sample_id for s in samples]


def _write_dataset(samples, data_dir, image_root=None):
    """records.jsonl + splits.json of scenes 0-2 (evaluation, calibration, SFT/RL) in ``data_dir``;
    images under ``image_root`` (default ``data_dir``), as the nuScenes converter lays them out."""
    third = scene_samples(2, 0, SyntheticConfig(samples_per_scene=3, image_size=56))
    write_records(samples + third, str(data_dir / "records.jsonl"), None if image_root is None else str(image_root))
    scene_of = {s.sample_id: s.scene_id for s in samples + third}
    SplitManifest(
        seed=42,
        sizes={"eval_scenes": 1, "calib_scenes": 1, "calib_samples": 3, "rl_prompts": 2, "num_rounds": 1},
        splits={
            "evaluation": {"scenes": ["scene-0000"], "samples": _ids(samples[:3])},
            "calibration": {"scenes": ["scene-0001"], "samples": _ids(samples[3:])},
            "sft_train": {"scenes": ["scene-0002"], "samples": _ids(third)},
            "rl_prompts": {"scenes": ["scene-0002"], "samples": _ids(third[:2])},
        },
        sample_scene=scene_of,
    ).save(str(data_dir / "splits.json"))


def test_evaluate_cli_reads_run_layout(tiny, tmp_path):
    path, samples = tiny
    run = tmp_path / "run"
    _write_dataset(samples, run / "data")
    run_command(
        [
            "stage=eval",
            f"run_dir={run}",
            "eval.name=sft",
            f"eval.model={path}",
            "eval.limit=2",
            "eval.batch_size=2",
            "rollout.max_response_tokens=3",
        ]
    )
    rows = E.read_jsonl(run / "eval" / "sft" / "evaluation.jsonl")
    assert [r["sample_id"] for r in rows] == _ids(samples[:2])
    settings = json.loads((run / "eval" / "sft" / "evaluation.config.json").read_text())["settings"]
    assert settings["group"]["n"] == 4 and settings["single"]["max_new_tokens"] == 3
    assert RunLayout(run).method_model("grpo", 2) == run / "grpo" / "model"


def test_eval_name_fire_is_the_last_configured_round_finished(tiny, tmp_path):
    """eval.name=fire: round `rounds` only, and only when every round finished (its done.json
    matches its model); an unfinished round is one error naming it, never an earlier round's model."""
    import shutil

    from recipe.fire_vla.engine.checkpoints.weights import dir_weights_hash
    from recipe.fire_vla.evaluation.evaluate import method_checkpoint

    path, _ = tiny
    layout = RunLayout(tmp_path / "run")
    for k in (1, 2, 10):  # round 10 is not one of rounds=2's
        shutil.copytree(path, layout.fire_round(k) / "model")
    done = {"final_weights_sha256": dir_weights_hash(layout.fire_round(1) / "model")}
    (layout.fire_round(1) / "done.json").write_text(json.dumps(done))
    with pytest.raises(ValueError, match=r"eval.name=fire: .*rounds=2, but round 2 is not finished"):
        method_checkpoint(layout, "fire", 2)
    (layout.fire_round(2) / "done.json").write_text(json.dumps(done))  # same weights: a copy of one model
    assert method_checkpoint(layout, "fire", 2) == layout.fire_round(2) / "model"
    assert method_checkpoint(layout, "fire", 1) == layout.fire_round(1) / "model"
    (layout.fire_round(1) / "done.json").unlink()  # round 1 redone and not finished: round 2 is stale
    with pytest.raises(ValueError, match="round 1 is not finished"):
        method_checkpoint(layout, "fire", 2)


def test_evaluate_and_calibrate_find_an_external_dataset(tiny, tmp_path):
    """A nuScenes-style run: records + splits outside the run dir, images under another root;
    the run's data.root / data.image_root (RUN/sft/config.json) locate them without flags."""
    path, samples = tiny
    run, dataset, dataroot = tmp_path / "run", tmp_path / "converted", tmp_path / "dataroot"
    _write_dataset(samples, dataset, image_root=dataroot)
    assert not (dataset / "images").exists() and (dataroot / "images").is_dir()
    (run / "sft").mkdir(parents=True)
    (run / "sft" / "config.json").write_text(
        json.dumps({"data": {"name": "nuscenes", "root": str(dataset), "image_root": str(dataroot)}})
    )
    assert run_view(run).dataset() == (dataset, str(dataroot))
    assert run_view(run, f"data.root={tmp_path / 'd'}", "data.image_root=/i").dataset() == (tmp_path / "d", "/i")
    assert run_view(tmp_path / "plain").dataset() == (tmp_path / "plain" / "data", str(tmp_path / "plain" / "data"))
    run_command(
        [
            "stage=eval",
            f"run_dir={run}",
            "eval.name=sft",
            f"eval.model={path}",
            "eval.split=calibration",
            "eval.batch_size=3",
            "rollout.max_response_tokens=3",
        ]
    )
    rows = E.read_jsonl(run / "eval" / "sft" / "calibration.jsonl")
    assert [r["sample_id"] for r in rows] == _ids(samples[3:])
    # the random tiny model answers nothing valid: give the candidates valid answers to calibrate on
    for i, row in enumerate(rows):
        for j, cand in enumerate(row["group"]):
            cand.update(valid=True, waypoints=row["gt"], reward=0.1 * (i + 1) + 0.01 * j)
    _write_rows(run / "eval" / "sft" / "calibration.jsonl", rows)
    result = run_command(["stage=calibrate", f"run_dir={run}"])  # its overlap check reads the external splits.json
    assert result["samples"] == 3 and result["calibration_scenes"] == ["scene-0001"]


# --- reading records back -------------------------------------------------------------------


def _cand(waypoints, reward, valid=True):
    return {
        "text": "",
        "finished": True,
        "num_tokens": 1,
        "waypoints": waypoints,
        "valid": valid,
        "reward": reward,
        "l2": [0.0] * 6,
        "avg_l2": 0.0,
    }


def _write_rows(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_load_eval_records_applies_fallback(tmp_path):
    good = (GT + [0.0, 1.0]).tolist()
    rows = [
        {
            "index": 0,
            "sample_id": "s0",
            "scene_id": "A",
            "gt": GT.tolist(),
            "single": _cand(good, 0.5),
            # the line claims reward 0.7 for an invalid candidate: it must count as 0
            "group": [_cand(good, 0.5), _cand(None, 0.7, valid=False)],
        },
        {
            "index": 1,
            "sample_id": "s1",
            "scene_id": "B",
            "gt": GT.tolist(),
            "single": _cand(None, 0.0, valid=False),
            "group": [_cand(good, 0.5), _cand(good, 0.5)],
        },
    ]
    _write_rows(tmp_path / "e.jsonl", rows)
    ids, scenes, gt, rec = R.load_eval_records(tmp_path / "e.jsonl")
    assert ids == ["s0", "s1"] and scenes == ["A", "B"] and gt.shape == (2, 6, 2)
    assert rec.pred.shape == (2, 2, 6, 2) and rec.pred_single.shape == (2, 1, 6, 2)
    assert rec.valid.tolist() == [[True, False], [True, True]]
    assert rec.reward.tolist() == [[0.5, 0.0], [0.5, 0.5]]
    assert rec.valid_single.tolist() == [[True], [False]] and rec.reward_single.tolist() == [[0.5], [0.0]]
    np.testing.assert_array_equal(rec.pred[0, 1], np.zeros((6, 2)))  # fallback: ego stays put
    np.testing.assert_array_equal(rec.pred[0, 0], GT + [0.0, 1.0])
    rows[1].pop("gt")
    _write_rows(tmp_path / "bad.jsonl", rows)
    with pytest.raises(ValueError, match="line 2: field 'gt' is missing"):
        R.load_eval_records(tmp_path / "bad.jsonl")


def test_load_eval_records_absurd_candidates_are_invalid(tmp_path):
    # lines as the evaluator wrote them before the coordinate bound: "valid" with absurd waypoints
    good = (GT + [0.0, 1.0]).tolist()
    absurd = {**_cand([[1e200, 0.0]] * 6, 0.0), "l2": [float("inf")] * 6, "avg_l2": float("inf")}
    rows = [
        {
            "index": 0,
            "sample_id": "s0",
            "scene_id": "A",
            "gt": GT.tolist(),
            "single": absurd,
            "group": [_cand(good, 0.5), _cand([[1e154, 1e154]] * 6, 0.0)],
        },
        {
            "index": 1,
            "sample_id": "s1",
            "scene_id": "B",
            "gt": GT.tolist(),
            "single": _cand(good, 0.5),
            "group": [_cand(good, float("nan")), _cand([[float("nan"), 0.0]] * 6, 0.5)],
        },
    ]
    _write_rows(tmp_path / "e.jsonl", rows)
    _, _, _, rec = R.load_eval_records(tmp_path / "e.jsonl")
    assert rec.valid_single.tolist() == [[False], [True]] and rec.reward_single.tolist() == [[0.0], [0.5]]
    assert rec.valid.tolist() == [[True, False], [False, False]]
    assert rec.reward.tolist() == [[0.5, 0.0], [0.0, 0.0]]
    np.testing.assert_array_equal(rec.pred_single[0, 0], np.zeros((6, 2)))
    np.testing.assert_array_equal(rec.pred[0, 1], np.zeros((6, 2)))
    assert np.all(np.isfinite(rec.pred))


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("gt", [[float("inf"), 0.0]] * 6, "line 2: 'gt' must be finite"),
        ("gt", [[1e200, 0.0]] * 6, "line 2: 'gt' must be finite"),
        ("gt", [[1.0, 0.0]] * 5, "line 2: 'gt' has shape"),
        ("single", _cand([[1.0, 0.0]] * 5, 0.5), "line 2: single candidate: 'waypoints' has shape"),
        ("single", _cand("far", 0.5), "line 2: single candidate: 'waypoints' is not"),
        ("single", _cand(GT.tolist(), "high"), "line 2: single candidate: 'reward' is not a number"),
    ],
)
def test_load_eval_records_refuses_broken_rows_by_file_and_line(tmp_path, field, value, message):
    rows = [
        {
            "index": i,
            "sample_id": f"s{i}",
            "scene_id": "A",
            "gt": GT.tolist(),
            "single": _cand(GT.tolist(), 1.0),
            "group": [_cand(GT.tolist(), 1.0)],
        }
        for i in range(2)
    ]
    rows[1][field] = value
    _write_rows(tmp_path / "e.jsonl", rows)
    with pytest.raises(ValueError, match=f"e.jsonl: {message}"):
        R.load_eval_records(tmp_path / "e.jsonl")


# --- calibration ----------------------------------------------------------------------------

# G=4 rewards of 5 calibration samples; None = invalid (reward 0).
CALIB = {
    "c0": [0.2, 0.2, 0.2, 0.2],  # mean 0.2, std 0
    "c1": [0.4, 0.6, 0.4, 0.6],  # mean 0.5, std 0.1
    "c2": [0.7, 0.9, 0.7, 0.9],  # mean 0.8, std 0.1
    "c3": [0.9, None, None, None],  # valid 0.25 < 0.5: not eligible
    "c4": [1.0, 0.6, 1.0, 0.6],
}  # mean 0.8, std 0.2
SCENE = {"c0": "K1", "c1": "K1", "c2": "K2", "c3": "K2", "c4": "K3"}


def _calib_file(path, ids=CALIB):
    rows = []
    for i, sid in enumerate(ids):
        group = [_cand(None, 0.0, False) if r is None else _cand(GT.tolist(), r) for r in CALIB[sid]]
        rows.append(
            {
                "index": i,
                "sample_id": sid,
                "scene_id": SCENE[sid],
                "gt": GT.tolist(),
                "single": group[0],
                "group": group,
            }
        )
    _write_rows(path, rows)
    return path


def _manifest(eval_scenes=("E1",), eval_samples=("e0",), calib_samples=tuple(CALIB)):
    scene_of = {**SCENE, **{s: eval_scenes[0] for s in eval_samples}, "t0": "T1", "t1": "T1"}
    calib_scenes = sorted({SCENE[s] for s in calib_samples})
    splits = {
        "sft_train": {"scenes": ["T1"], "samples": ["t0", "t1"]},
        "rl_prompts": {"scenes": ["T1"], "samples": ["t0", "t1"]},
        "calibration": {"scenes": calib_scenes, "samples": list(calib_samples)},
        "evaluation": {"scenes": list(eval_scenes), "samples": list(eval_samples)},
    }
    sizes = {
        "eval_scenes": len(eval_scenes),
        "calib_scenes": len(calib_scenes),
        "calib_samples": len(calib_samples),
        "rl_prompts": 2,
        "num_rounds": 1,
    }
    return SplitManifest(seed=42, sizes=sizes, splits=splits, sample_scene=scene_of)


def test_calibrate_detector_hand_computed(tmp_path):
    out = tmp_path / "eval" / "detector.json"
    result = C.calibrate_detector(_calib_file(tmp_path / "cal.jsonl"), _manifest(), out)
    # eligible c0, c1, c2, c4: means sorted [0.2, 0.5, 0.8, 0.8], linear q=0.3 at position 0.9:
    # 0.2 + 0.9 * 0.3 = 0.47; stds sorted [0, 0.1, 0.1, 0.2]: 0 + 0.9 * 0.1 = 0.09
    det = FrozenDetector.load(out)
    assert det.mean_max == pytest.approx(0.47) and det.std_max == pytest.approx(0.09) and det.min_valid == 0.5
    assert result["samples"] == 5 and result["eligible_samples"] == 4 and result["group_size"] == 4
    assert result["calibration_scenes"] == ["K1", "K2", "K3"]
    assert result["flagged_on_calibration"] == 1  # only c0 (c3: mean 0.225 but validity 0.25)
    assert json.loads(out.read_text())["mean_max"] == det.mean_max  # read back unchanged


def test_calibrate_refuses_overlap(tmp_path):
    cal = _calib_file(tmp_path / "cal.jsonl")
    out = tmp_path / "detector.json"
    with pytest.raises(C.CalibrationOverlapError, match="scenes in both calibration and evaluation: 'K2'"):
        C.calibrate_detector(cal, _manifest(eval_scenes=("K2",)), out)
    with pytest.raises(C.CalibrationOverlapError, match="samples in both"):
        C.calibrate_detector(cal, _manifest(eval_samples=("c1",)), out)
    # records outside the calibration split (here c4 is missing from it)
    with pytest.raises(C.CalibrationOverlapError, match="not in the calibration split: 'c4'"):
        C.calibrate_detector(cal, _manifest(calib_samples=("c0", "c1", "c2", "c3")), out)
    assert not out.exists()
    with pytest.raises(C.CalibrationOverlapError, match="from calibration scenes: 'K1'"):
        C.check_evaluation_against({"calibration_scenes": ["K1"]}, ["E1", "K1"])


def test_calibrate_cli(tmp_path):
    run = tmp_path / "run"
    _calib_file(run / "eval" / "sft" / "calibration.jsonl")
    _manifest().save(str(run / "data" / "splits.json"))
    result = run_command(["stage=calibrate", f"run_dir={run}"])
    assert result["mean_max"] == pytest.approx(0.47)
    assert FrozenDetector.load(run / "eval" / "detector.json").std_max == pytest.approx(0.09)
