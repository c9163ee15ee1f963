"""The task seam: config group, task registry, the reaching task's reward / scenes / renderer /
records / prompts, the trainer scoring with the configured task's reward, and frozen driving
values of the plugin (so the second task changed nothing for driving)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from fire_plugin.groups import group_stats, grpo_advantages
from fire_plugin.psd import capped_jsd
from fire_plugin.reward import REWARDS, compute_score
from fire_plugin.router import route_unresolved
from fire_plugin.trajectory import parse_waypoints
from recipe.fire_vla.config import as_config, compose_config
from recipe.fire_vla.data import prompts
from recipe.fire_vla.data.records import DRIVING_SCHEMA, RecordError, load_records
from recipe.fire_vla.engine.models.tiny_model import build_tokenizer
from recipe.fire_vla.engine.sampling.sequences import Response
from recipe.fire_vla.engine.training.trainer import Job, Trainer
from recipe.fire_vla.evaluation import evaluate as E
from recipe.fire_vla.tasks import make_task
from recipe.fire_vla.tasks import reaching as RCH
from recipe.fire_vla.tasks.reaching_render import COLOURS, Block, render_table_view

ROOT = Path(__file__).resolve().parents[2]
REACHING = {"name": "reaching", "reward": "reaching_3d", "num_points": 8, "dim": 3}


def _answer(points) -> str:
    return "<answer>" + ", ".join("(" + ", ".join(f"{v:.2f}" for v in p) + ")" for p in points) + "</answer>"


# ---- config group and registry --------------------------------------------------------------


def test_task_group_selects_the_settings():
    driving, reaching = compose_config([]).task, compose_config(["task=reaching"]).task
    assert (driving.name, driving.reward, driving.num_points, driving.dim) == ("driving", "trajectory", 6, 2)
    assert dict(driving.horizons) == {"1s": 1, "2s": 3, "3s": 5} and driving.severe_threshold == 10.0
    assert (reaching.name, reaching.reward, reaching.num_points, reaching.dim) == ("reaching", "reaching_3d", 8, 3)
    # the reaching horizons replace driving's (no key-wise merge with the schema default)
    assert dict(reaching.horizons) == {"0.5s": 1, "1s": 3, "2s": 7}
    # a preset's task-specific sizes: demo's 128 response tokens cannot hold 8 triples
    assert compose_config(["task=reaching"]).rollout.max_response_tokens == 192
    assert compose_config([]).rollout.max_response_tokens == 128


def test_driving_task_is_the_existing_code_unchanged():
    task = make_task()
    assert task.student_context is prompts.student_context and task.sft_target is prompts.sft_target
    assert task.teacher_context is prompts.teacher_context and task.text_corpus is prompts.text_corpus
    assert task.schema == DRIVING_SCHEMA and task.horizons == {"1s": 1, "2s": 3, "3s": 5}


def test_make_task_refuses_settings_its_data_cannot_meet():
    with pytest.raises(ValueError, match="task.num_points=8"):
        make_task({"num_points": 8})  # driving records hold 6 x 2
    with pytest.raises(ValueError, match="reaching answers"):
        make_task({**REACHING, "dim": 2})
    with pytest.raises(ValueError, match="'2s' is waypoint index 7, outside 0..3"):
        make_task({**REACHING, "num_points": 4, "horizons": {"1s": 3, "2s": 7}})
    with pytest.raises(KeyError, match="unknown task 'juggling'; registered: driving, reaching"):
        make_task({"name": "juggling"})
    # reaching without horizons: the 2nd, 4th and last waypoint at 0.25 s
    assert make_task({**REACHING, "num_points": 6}).horizons == {"0.5s": 1, "1s": 3, "1.5s": 5}


# ---- reaching reward ------------------------------------------------------------------------


def test_reaching_reward_hand_computed_and_registered():
    assert REWARDS.get("reaching_3d") is RCH.reaching_score
    gt = np.tile([0.10, 0.20, 0.05], (8, 1))
    # every waypoint 5 cm off (3-4-0 cm): mean squared distance 0.0025 = 1 tolerance^2 -> 1/(1+1)
    out = RCH.reaching_score("r", "ok " + _answer(gt + [0.03, 0.04, 0.0]), gt.tolist())
    assert out["valid"] and out["score"] == pytest.approx(0.5) and out["l2"] == pytest.approx(0.05)
    # one waypoint 10 cm off in z, seven exact: msd 0.01 / 8 = 0.00125 = 0.5 tolerance^2 -> 2/3
    pred = gt.copy()
    pred[3, 2] += 0.10
    assert RCH.reaching_score("r", _answer(pred), gt)["score"] == pytest.approx(2 / 3)
    # the driving reward on the same answer would be 1 / (1 + 0.00125) ~ 0.9988: not what is used
    assert compute_score("r", _answer(pred), gt)["score"] == pytest.approx(1 / 1.00125)
    for bad in (_answer(gt[:7]), _answer(gt[:, :2]), _answer(gt)[:-3], "no answer"):
        assert RCH.reaching_score("r", bad, gt) == {
            "score": 0.0,
            "valid": False,
            "l2": pytest.approx(float("nan"), nan_ok=True),
        }
    with pytest.raises(ValueError, match="dimension 3"):
        RCH.reaching_score("r", _answer(gt), np.zeros((6, 2)))


def test_score_candidate_uses_the_given_reward():
    gt = np.tile([0.10, 0.20, 0.05], (8, 1))
    c = E.score_candidate(_answer(gt + [0.03, 0.04, 0.0]), gt, np.zeros((8, 3)), RCH.reaching_score)
    assert c["valid"] and c["reward"] == pytest.approx(0.5) and c["avg_l2"] == pytest.approx(0.05)
    # invalid: reward 0, L2 from the all-zero fallback = |gt_t| = sqrt(0.01 + 0.04 + 0.0025)
    c = E.score_candidate(_answer(gt[:, :2]), gt, np.zeros((8, 3)), RCH.reaching_score)
    assert not c["valid"] and c["reward"] == 0.0 and c["avg_l2"] == pytest.approx(0.0525**0.5)


# ---- reaching scenes, renderer, records, prompts ---------------------------------------------


def test_renderer_pixels_hand_computed():
    # 112 px: top view rows 0..74 (x 0.75 -> 0.15 m), front view rows 75..111 (z 0.40 -> 0 m);
    # column of y: (0.35 - y) / 0.7 * 111
    img = render_table_view([Block("red", 0.45, 0.0, 0.06, 0.05)], (0.30, 0.20, 0.10), 112)
    assert img.size == (112, 112)
    assert img.getpixel((55, 37)) == COLOURS["red"]  # x 0.45 -> row 37, y 0 -> col 55.5
    assert img.getpixel((55, 108)) == COLOURS["red"]  # z 0.025 -> row 75 + 0.375/0.4*36 = 108.75
    assert img.getpixel((55, 100)) != COLOURS["red"]  # z 0.12, above the 5 cm block
    assert img.getpixel((24, 102)) == (20, 20, 20)  # end effector: y 0.2 -> col 23.8, z 0.1 -> row 102
    same = render_table_view([Block("red", 0.45, 0.0, 0.06, 0.05)], (0.30, 0.20, 0.10), 112)
    assert same.tobytes() == img.tobytes()


def test_scenes_are_deterministic_and_consistent():
    cfg = RCH.ReachingConfig(samples_per_scene=6, image_size=56)
    a, b = RCH.scene_samples(2, seed=7, cfg=cfg), RCH.scene_samples(2, seed=7, cfg=cfg)
    assert [s.image.tobytes() for s in a] == [s.image.tobytes() for s in b]
    assert all(np.array_equal(x.future, y.future) for x, y in zip(a, b))
    assert not np.array_equal(a[0].future, RCH.scene_samples(2, seed=8, cfg=cfg)[0].future)
    for s in a:
        assert s.future.shape == (8, 3) and s.history[-1] == {"t": 0.0, "x": 0.0, "y": 0.0, "z": 0.0}
        path = np.asarray(s.meta["end_effector"]) + s.future
        # the end effector never goes below the target block's top, and ends above it or on the way
        assert path[:, 2].min() >= s.meta["target"][2] - 1e-3
    # consecutive samples see the same motion: sample k+1's "now" is sample k's first waypoint
    np.testing.assert_allclose(
        np.asarray(a[1].meta["end_effector"]), np.asarray(a[0].meta["end_effector"]) + a[0].future[0], atol=1e-3
    )


def test_reaching_records_round_trip_with_their_schema(tmp_path):
    summary = RCH.write_dataset(
        str(tmp_path),
        4,
        seed=0,
        cfg=RCH.ReachingConfig(3, 56),
        split_sizes={"eval_scenes": 1, "calib_scenes": 1, "calib_samples": 2, "rl_prompts": 2, "num_rounds": 1},
        split_seed=42,
    )
    assert summary["samples"] == 12
    task = make_task(REACHING)
    records = load_records(str(tmp_path / "records.jsonl"), schema=task.schema)
    fresh = RCH.scene_samples(0, 0, RCH.ReachingConfig(3, 56))
    np.testing.assert_allclose(records[0].future, fresh[0].future, atol=1e-6)
    with pytest.raises(RecordError, match="row 1: field 'history\\[0\\]' has unknown keys \\['z'\\]"):
        load_records(str(tmp_path / "records.jsonl"))  # the driving schema
    # the reaching schema's own plausible range: an arm moves metres, not the driving task's kilometre
    import json

    rows = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    rows[1]["future"][2][2] = 40.0
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(RecordError, match=r"row 2: field 'future\[2\]\.z' is 40\.0, beyond the plausible \+-5"):
        load_records(str(tmp_path / "records.jsonl"), schema=task.schema)


def test_reaching_prompts():
    task = make_task(REACHING)
    s = RCH.scene_samples(0, 0, RCH.ReachingConfig(2, 56))[0]
    student = task.student_context(s)
    text = student[0]["content"][1]["text"]
    assert f"Pick up the {s.meta['target_colour']} block." in text and "next 8 end-effector waypoints" in text
    assert "<priv>" not in text
    teacher = task.teacher_context(s, student)
    priv = teacher[0]["content"][-1]["text"]
    assert priv.startswith("<priv>(") and priv.count("(") == 8 and student[0]["content"][-1]["text"] == text
    # the SFT target is a valid answer holding the rounded future: full reward against it
    target = task.sft_target(s)
    assert RCH.reaching_score("t", target, np.round(s.future, 2))["score"] == 1.0
    assert parse_waypoints(target, 8, 3) is not None


# ---- the trainer scores with the configured task's reward ----------------------------------


class CannedWorkers:
    """Rollout stand-in: per prompt, one answer of 8 zero triples and one driving-style answer."""

    def __init__(self):
        self.valid = _answer(np.zeros((8, 3)))
        self.driving = _answer(np.zeros((6, 2)))

    def generate(self, messages, sampling, chunk, forbidden=None):
        texts = [self.valid if i % 2 == 0 else self.driving for i in range(len(messages))]
        return [
            Response(list(range(len(t))), t, torch.tensor([[i, i + 1] for i in range(len(t))]), True) for t in texts
        ]

    def teacher_topk(self, messages, token_ids, masks, micro, privileged=True):
        return [(torch.zeros((int(m.sum()), 16), dtype=torch.long), torch.zeros((int(m.sum()), 16))) for m in masks]

    def teacher_answer_nll(self, messages, targets, masks, micro, privileged):
        return [1.0] * len(messages)

    def update(self, items, totals, micro):
        self.items = items
        return {}


def test_trainer_uses_the_task_reward(tmp_path):
    cfg = as_config(compose_config(["task=reaching", "preset=smoke", f"run_dir={tmp_path}"]))
    task = make_task(cfg.task)
    samples = RCH.scene_samples(0, 0, RCH.ReachingConfig(2, 56))
    # ground truths by hand: A all at (3, 4, 0) cm -> |gt|^2 = 0.0025 (1 tolerance^2) -> r = 1/2;
    # B all at (6, 0, 8) cm -> |gt|^2 = 0.01 (4 tolerance^2) -> r = 1/5
    samples[0].future, samples[1].future = np.tile([0.03, 0.04, 0.0], (8, 1)), np.tile([0.06, 0.0, 0.08], (8, 1))
    job = Job(
        name="fire/round1",
        out_dir=tmp_path,
        task=task,
        samples=samples,
        init_path="unused",
        teacher_path="unused",
        shuffle_seed=0,
    )
    trainer = Trainer(cfg, job)
    trainer._tokenizer = build_tokenizer(task.text_corpus(samples), vocab_size=400)  # the routed prompts' targets
    metrics = trainer.step(CannedWorkers(), 0)
    # (1/2 + 0 + 1/5 + 0) / 4: the driving-format answers are invalid for the 3-D task
    assert metrics["reward_mean"] == pytest.approx(0.175)
    assert metrics["valid_fraction"] == 0.5 and metrics["mean_l2"] == pytest.approx(0.075)  # (0.05 + 0.1) / 2


# ---- the plugin did not change behaviour for driving ---------------------------------------


def test_plugin_driving_values_frozen():
    gt = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0], [6.0, 0.0]]
    # 5 exact pairs, the last 3 m off: msd 9/6 -> 1/(1 + 1.5) = 0.4, Avg L2 3/6 = 0.5
    text = "r <answer>(1, 0), (2, 0), [3, 0], (4, 0), (5, 0), (6, 3)</answer>"
    assert compute_score("d", text, gt) == {"score": pytest.approx(0.4), "valid": True, "l2": pytest.approx(0.5)}
    assert REWARDS.get("trajectory") is compute_score
    assert parse_waypoints(text).tolist() == [[1, 0], [2, 0], [3, 0], [4, 0], [5, 0], [6, 3]]
    assert parse_waypoints(text.replace("(6, 3)", "(6, 3, 0)")) is None
    # group stats and route: means [0.1, 0, 0.7, 0.5], stds [0, 0, 0.2, 0.5], valid [1, 0, 1, 0.5]
    rewards = torch.tensor([[0.1, 0.1], [0.0, 0.0], [0.5, 0.9], [1.0, 0.0]], dtype=torch.float64)
    valid = torch.tensor([[True, True], [False, False], [True, True], [True, False]])
    stats = group_stats(rewards, valid)
    # quantile 0.5 (linear): mean <= 0.3, std <= 0.1, valid >= 0.5 -> group 0 only;
    # 0.3: mean <= 0.09 -> group 1, which fails validity -> none
    assert route_unresolved(stats, quantile=0.5).tolist() == [True, False, False, False]
    assert route_unresolved(stats, quantile=0.3).tolist() == [False, False, False, False]
    # Eq. 2: (r - mean) / (std + 1e-6); group 2: +-0.2 / 0.200001
    np.testing.assert_allclose(grpo_advantages(rewards)[2].numpy(), [-0.2 / 0.200001, 0.2 / 0.200001])
    # Eq. 6, beta 0.5: P_S (1/2, 1/2, 0), P_T (1, 0, 0), M (3/4, 1/4, 0):
    # J = 0.5 [0.5 ln(2/3) + 0.5 ln 2] + 0.5 ln(4/3) = 0.2157616; capped at 0.05
    p_s, p_t = torch.tensor([[0.5, 0.5, 0.0]]), torch.tensor([[1.0, 0.0, 0.0]])
    assert capped_jsd(p_s, p_t, cap=float("inf")).item() == pytest.approx(0.2157616, abs=1e-6)
    assert capped_jsd(p_s, p_t).item() == pytest.approx(0.05)


def test_plugin_names_no_task():
    for path in (ROOT / "fire_plugin").rglob("*.py"):
        source = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+recipe", source, re.M), path
        # no task named in code (a docstring may mention one as an example)
        assert not re.search(r"[\"'](driving|reaching)[\"']|task\s*==", source), path


def test_value_leak_guard_has_no_false_positive_on_the_built_in_datasets():
    """Issue 22, case 7: the by-value guard on every student prompt of the demo-size synthetic
    driving and reaching datasets (40 scenes x 12 samples each), against each sample's own future."""
    from fire_plugin.privileged import FutureValues, _texts
    from recipe.fire_vla.data.synthetic import SyntheticConfig, generate_scenes

    driving = generate_scenes(40, seed=42, cfg=SyntheticConfig(samples_per_scene=12))
    reaching = [s for i in range(40) for s in RCH.scene_samples(i, 42, RCH.ReachingConfig(samples_per_scene=12))]
    for name, samples in (("driving", driving), ("reaching", reaching)):
        task = make_task(compose_config([f"task={name}"]).task)
        flagged = [
            s.sample_id for s in samples if FutureValues.of(s.future).found_in("".join(_texts(task.student_context(s))))
        ]
        assert len(samples) == 480 and flagged == [], f"{name}: {len(flagged)} false positives: {flagged[:5]}"
