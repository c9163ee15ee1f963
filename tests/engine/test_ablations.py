"""The ablation keys (issue 30, item 3) and the mechanism numbers (item 2), checked on what the trainer
sends its workers: the teacher's context, the routed groups, the teacher kept or promoted, and the
per-update teacher NLL of the true answer; refused combinations; the round's movement statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fire_plugin.groups import group_stats
from fire_plugin.router import route_groups, route_unresolved
from fire_plugin.settings import FireSettings
from fire_plugin.trajectory import format_answer
from recipe.fire_vla.config import as_config, compose_config
from recipe.fire_vla.data.synthetic import SyntheticConfig, generate_scenes
from recipe.fire_vla.engine.models.tiny_model import build_tokenizer
from recipe.fire_vla.engine.sampling.sequences import Response
from recipe.fire_vla.engine.training.probe import matched_controls, psd_movement
from recipe.fire_vla.engine.training.trainer import Job, Trainer
from recipe.fire_vla.evaluation.mechanism import movement_table, teacher_nll_table
from recipe.fire_vla.tasks import make_task
from recipe.fire_vla.validation import validate_config

# Per group of G=2 answers: metres added to every waypoint of the truth (None: no answer).
# Rewards 1/(1 + d^2): group 0 (0, 0) mean 1; group 1 (3, 3) mean 0.1 std 0 -> the gate's;
# group 2 (0, None) mean 0.5 std 0.5; group 3 (None, None) invalid; group 4 (2, 2) mean 0.2 std 0;
# group 5 (1, 1) mean 0.5 std 0.
OFFSETS = [(0, 0), (3, 3), (0, None), (None, None), (2, 2), (1, 1)]


def _response(text: str) -> Response:
    return Response(list(range(len(text))), text, torch.tensor([[i, i + 1] for i in range(len(text))]), True)


class Recorder:
    """Worker stand-in: canned answers per group (OFFSETS); records what the teacher and the update get."""

    def __init__(self, samples):
        self.samples, self.topk, self.nll = samples, [], []

    def generate(self, messages, sampling, chunk, forbidden=None):
        out = []
        for k, offset in enumerate(o for pair in OFFSETS for o in pair):
            future = self.samples[k // 2].future
            # a distance of d metres at every waypoint: d / sqrt(2) on each axis
            out.append(
                _response(
                    "no answer" if offset is None else "go " + format_answer(np.asarray(future) + offset / np.sqrt(2))
                )
            )
        return out[: len(messages)]

    def teacher_topk(self, messages, token_ids, masks, micro, privileged=True):
        self.topk.append((messages, privileged))
        return [(torch.zeros((int(m.sum()), 16), dtype=torch.long), torch.zeros((int(m.sum()), 16))) for m in masks]

    def teacher_answer_nll(self, messages, targets, masks, micro, privileged):
        self.nll.append((messages, targets, masks, privileged))
        return [0.25 if privileged else 1.0] * len(messages)

    def update(self, items, totals, micro):
        self.items = items
        return {}


@pytest.fixture(scope="module")
def samples():
    return generate_scenes(2, seed=3, cfg=SyntheticConfig(samples_per_scene=3, image_size=56))


@pytest.fixture(scope="module")
def tokenizer(samples):
    task = make_task()
    return build_tokenizer(task.text_corpus(samples), vocab_size=400)


def _step(tmp_path, samples, tokenizer, *overrides, step=0):
    cfg = as_config(
        compose_config(
            [
                "preset=smoke",
                f"run_dir={tmp_path}",
                "trainer.prompts_per_update=6",
                "data.rl_prompts=12",  # 6 a round: the job's own 6 samples
                "algorithm.route_quantile=0.5",
                *overrides,
            ]
        )
    )
    validate_config(cfg)
    job = Job(
        name="fire/round1",
        out_dir=tmp_path,
        task=make_task(cfg.task),
        samples=samples,
        init_path="unused",
        teacher_path="unused",
        shuffle_seed=0,
    )
    trainer = Trainer(cfg, job)
    trainer.order = np.arange(6)[None].repeat(4, 0)  # the canned answers follow the samples' order
    trainer._tokenizer = tokenizer
    workers = Recorder(samples)
    return trainer.step(workers, step), workers


def _routed_groups(workers) -> list[int]:
    return sorted({it["group_id"] for it in workers.items if it["routed"]})


def test_the_paper_route_and_the_mechanism_numbers(tmp_path, samples, tokenizer):
    metrics, w = _step(tmp_path, samples, tokenizer)
    # quantile 0.5 of means [1, .1, .5, 0, .2, .5] is 0.35, of stds [0, 0, .5, 0, 0, 0] is 0: groups 1 and 4
    assert _routed_groups(w) == [1, 4] and metrics["routed_prompt_ids"] == [samples[1].sample_id, samples[4].sample_id]
    ((sent, privileged),) = w.topk
    assert privileged and all("<priv>" in json.dumps(m, default=str) for m in sent)
    # the NLL of the true answer: once with c^T, once with c^S, on the routed prompts' SFT targets
    (priv_msgs, targets, masks, p1), (plain_msgs, targets2, _, p2) = w.nll
    assert (p1, p2) == (True, False) and targets == targets2 and len(targets) == 2
    assert all("<priv>" in json.dumps(m, default=str) for m in priv_msgs)
    assert not any("<priv>" in json.dumps(m, default=str) for m in plain_msgs)
    task = make_task()
    answer = tokenizer.decode([t for t, keep in zip(targets[0], masks[0]) if keep])
    assert (
        answer in format_answer(samples[1].future)
        and answer.startswith("(")
        and task.sft_target(samples[1]).endswith(format_answer(samples[1].future))
    )
    assert metrics["routed_nll_privileged"] == [0.25, 0.25] and metrics["routed_nll_student"] == [1.0, 1.0]
    assert metrics["teacher_nll_halved_fraction"] == 1.0


def test_teacher_context_student_sends_the_student_context(tmp_path, samples, tokenizer):
    _, paper = _step(tmp_path / "a", samples, tokenizer)
    _, control = _step(tmp_path / "b", samples, tokenizer, "algorithm.teacher_context=student")
    ((sent, privileged),) = control.topk
    assert not privileged and not any("<priv>" in json.dumps(m, default=str) for m in sent)
    student = [it["messages"] for it in control.items if it["routed"]]
    assert sent == student
    assert _routed_groups(control) == _routed_groups(paper)  # same route, only the context differs


def test_route_valid_and_random(tmp_path, samples, tokenizer):
    _, w = _step(tmp_path / "v", samples, tokenizer, "algorithm.route=valid")
    assert _routed_groups(w) == [0, 1, 2, 4, 5]  # every group with >= half valid answers; group 3 has none
    drawn = set()
    for step in range(4):
        _, w = _step(tmp_path / f"r{step}", samples, tokenizer, "algorithm.route=random", step=step)
        groups = _routed_groups(w)
        assert len(groups) == 2 and 3 not in groups  # as many as the gate, among the valid groups
        drawn.add(tuple(groups))
        _, again = _step(tmp_path / f"s{step}", samples, tokenizer, "algorithm.route=random", step=step)
        assert _routed_groups(again) == groups  # the update's own seed: a resume draws the same
    assert len(drawn) > 1


def test_route_groups_by_hand():
    rewards = torch.tensor([[0.1, 0.1], [0.0, 0.0], [0.5, 0.9], [1.0, 0.0], [0.2, 0.2]], dtype=torch.float64)
    valid = torch.tensor([[True, True], [False, False], [True, True], [True, False], [True, True]])
    stats = group_stats(rewards, valid)
    gate = route_unresolved(stats, quantile=0.5)
    assert (
        route_groups(stats, "unresolved", quantile=0.5).tolist() == gate.tolist() == [True, False, False, False, True]
    )
    assert route_groups(stats, "valid").tolist() == [True, False, True, True, True]
    for seed in range(10):
        pick = route_groups(stats, "random", quantile=0.5, seed=seed)
        assert int(pick.sum()) == 2 and not bool(pick[1])
    with pytest.raises(ValueError, match="needs a seed"):
        route_groups(stats, "random")
    with pytest.raises(ValueError, match="route: expected one of unresolved, valid, random"):
        FireSettings(route="all")


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["algorithm=grpo", "algorithm.route=random"], "has no routed PSD to ablate"),
        (["algorithm=grpo", "algorithm.teacher_context=student"], "use algorithm=fire"),
        (["algorithm.psd_lambda=0", "algorithm.teacher_context=student"], "psd_lambda=0"),
        (["rounds=1", "algorithm.teacher_promotion=false"], "promotion needs rounds >= 2"),
        (["algorithm.route=everything"], "algorithm.route: expected one of unresolved, valid, random"),
    ],
)
def test_ablations_that_change_nothing_are_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(compose_config(overrides))


def test_teacher_promotion_off_keeps_round_one_teacher(tmp_path, monkeypatch):
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import rl_job

    def cfg(*o):
        return as_config(compose_config(["preset=smoke", f"run_dir={tmp_path}", "+round=2", *o]))

    layout = RunLayout(tmp_path)
    for d in (layout.fire_round(1) / "model", tmp_path / "elsewhere" / "sft"):
        d.mkdir(parents=True)
        (d / "config.json").write_text("{}")
    data = ({}, type("M", (), {"samples": lambda self, split: []})())
    with pytest.raises(FileNotFoundError, match="teacher_promotion=false keeps round 1's teacher"):
        rl_job(cfg("algorithm.teacher_promotion=false"), layout, make_task(), data)
    (layout.fire_round(1) / "done.json").write_text(json.dumps({"teacher_path": str(tmp_path / "elsewhere" / "sft")}))
    monkeypatch.setattr("recipe.fire_vla.pipeline.round_prompts", lambda manifest, k, rounds: [])
    kept = rl_job(cfg("algorithm.teacher_promotion=false"), layout, make_task(), data)
    promoted = rl_job(cfg(), layout, make_task(), data)
    assert kept.init_path == promoted.init_path == promoted.teacher_path == str(layout.fire_round(1) / "model")
    assert kept.teacher_path == str(tmp_path / "elsewhere" / "sft")


def test_movement_by_hand():
    start = {"a": 0.10, "b": 0.50, "c": 0.12, "d": 0.30, "e": 0.11}
    end = {"a": 0.30, "b": 0.50, "c": 0.15, "d": 0.20, "e": 0.21}
    # a -> c (0.02 away), e -> then the nearest left of b, d: d (0.19 away)
    assert matched_controls(start, ["a", "e"]) == ["c", "d"]
    m = psd_movement(start, end, ["a", "e"], {k: "s" + k for k in start}, n_boot=200, seed=0)
    # routed changes (0.2, 0.1), controls (0.03, -0.1): difference 0.15 - (-0.035) = 0.185
    assert m["pairs"] == 2 and m["difference"] == pytest.approx(0.185)
    assert m["routed_start"] == pytest.approx(0.105) and m["control_end"] == pytest.approx(0.175)
    assert m["ci_low"] <= m["difference"] <= m["ci_high"]
    assert psd_movement(start, end, [], {}, 10, 0)["pairs"] == 0


def test_mechanism_tables_from_the_round_files(tmp_path):
    r1 = tmp_path / "fire" / "round1"
    r1.mkdir(parents=True)
    rows = [
        {
            "update": 0,
            "routed_nll_privileged": [0.2, 0.9],
            "routed_nll_student": [1.0, 1.0],
            "psd_tokens": 10,
            "psd_capped_fraction": 0.5,
        },
        {
            "update": 1,
            "routed_nll_privileged": [0.3],
            "routed_nll_student": [0.5],
            "psd_tokens": 30,
            "psd_capped_fraction": 0.1,
        },
    ]
    (r1 / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    table = teacher_nll_table(tmp_path)
    (v,) = table.values
    # 3 routed prompts; halved: 0.2 <= 0.5 yes, 0.9 no, 0.3 <= 0.25 no -> 1/3; lower: 0.2, 0.9, 0.3 all -> 3/3
    assert v["routed_prompts"] == 3 and v["halved_fraction"] == pytest.approx(1 / 3) and v["better_fraction"] == 1.0
    assert v["nll_privileged"] == pytest.approx(1.4 / 3) and v["capped_fraction"] == pytest.approx((5 + 3) / 40)
    assert "fewer than 80%" in table.notes[-1] and "knows less" not in table.notes[-1]
    (r1 / "metrics.jsonl").write_text(json.dumps({**rows[0], "routed_nll_privileged": [1.2, 1.1]}) + "\n")
    assert "raises the teacher's NLL" in teacher_nll_table(tmp_path).notes[-1]
    (r1 / "psd_movement.json").write_text(
        json.dumps(
            {
                "pairs": 1,
                "routed_start": 0.1,
                "routed_end": 0.2,
                "control_start": 0.1,
                "control_end": 0.1,
                "difference": 0.1,
                "ci_low": 0.05,
                "ci_high": 0.15,
                "interpretation": "x",
            }
        )
    )
    assert movement_table(tmp_path).rows[0][4] == "+0.1000 [+0.0500, +0.1500]"
