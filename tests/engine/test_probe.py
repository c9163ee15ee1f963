"""The teacher probe (issue 23, "the mechanism in numbers"): which routed prompts it answers, what
it compares, and the report's row per round. The teacher itself is a stand-in here; the smoke
chain (tests/tasks/test_reaching_chain.py) runs the real one."""

from __future__ import annotations

import json
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from fire_plugin.hooks import REWARD_HOOKS
from fire_plugin.trajectory import format_answer
from recipe.fire_vla.engine.training import probe as P
from recipe.fire_vla.evaluation.mechanism import teacher_probe_table
from recipe.fire_vla.tasks import make_task


def _metrics(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_routed_prompts_are_read_back_from_every_update(tmp_path):
    path = _metrics(
        tmp_path / "metrics.jsonl",
        [
            {"update": 0, "routed_prompt_ids": ["a", "b"], "routed_reward_mean": [0.1, 0.2]},
            {"update": 1, "routed_prompt_ids": [], "routed_reward_mean": []},
            {"update": 2, "routed_prompt_ids": ["c"], "routed_reward_mean": [0.05]},
        ],
    )
    assert P.routed_prompts(path) == {"a": 0.1, "b": 0.2, "c": 0.05}


def test_probe_sample_is_seeded_in_routed_order_and_takes_all_when_few():
    routed = {k: 0.0 for k in "abcdefgh"}
    one, again = P.probe_sample(routed, 3, seed=7), P.probe_sample(routed, 3, seed=7)
    assert one == again and len(one) == 3 and one == sorted(one, key=list(routed).index)
    assert P.probe_sample(routed, 20, seed=7) == list(routed)
    assert P.probe_sample({}, 4, seed=0) == []


@dataclass
class _Answer:
    text: str


class _Workers:
    """Answers each teacher prompt with a fixed text and records what it was sent."""

    def __init__(self, texts):
        self.texts, self.sent = texts, None

    def teacher_generate(self, messages, sampling, privileged=True):
        self.sent = (messages, sampling)
        self.privileged = privileged
        return [_Answer(t) for t in self.texts[: len(messages)]]


def test_teacher_answers_from_its_privileged_context_and_is_scored_with_the_task_reward(tmp_path):
    task = make_task()
    future = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0], [6.0, 0.0]])
    samples = [
        SimpleNamespace(sample_id=i, future=future + k, image=None, history=None) for k, i in enumerate(("s0", "s1"))
    ]
    exact = format_answer(future)
    path = _metrics(
        tmp_path / "metrics.jsonl",
        [{"update": 0, "routed_prompt_ids": ["s0", "s1"], "routed_reward_mean": [0.25, 0.5]}],
    )
    job = SimpleNamespace(
        samples=samples,
        task=SimpleNamespace(
            student_context=lambda s: [{"role": "user", "content": f"prompt {s.sample_id}"}],
            teacher_context=lambda s, m: m + [{"role": "user", "content": f"<priv>{s.future.tolist()}</priv>"}],
        ),
    )
    workers = _Workers([exact, "no answer"])
    reward = REWARD_HOOKS.get("score_function")(task.reward)
    out = P.teacher_probe(workers, job, reward, path, n=16, seed=0, max_new_tokens=64)
    messages, sampling = workers.sent
    assert all("<priv>" in m[-1]["content"] for m in messages)  # c^T, not the student's prompt
    assert sampling.temperature == 0.0 and sampling.max_new_tokens == 64  # greedy
    assert out["prompts"] == out["routed_prompts"] == 2 and out["sample_ids"] == ["s0", "s1"]
    # s0: the exact future -> reward 1 (Eq. 1); s1: no answer span -> 0
    assert [p["teacher_reward"] for p in out["per_prompt"]] == [1.0, 0.0]
    assert out["teacher_reward"] == pytest.approx(0.5) and out["teacher_valid"] == pytest.approx(0.5)
    assert out["student_reward"] == pytest.approx(0.375)


def test_no_routed_prompt_means_no_teacher_call(tmp_path):
    path = _metrics(tmp_path / "metrics.jsonl", [{"update": 0, "routed_prompt_ids": [], "routed_reward_mean": []}])
    workers = _Workers([])
    out = P.teacher_probe(workers, SimpleNamespace(samples=[], task=None), None, path, 16, 0, 64)
    assert workers.sent is None and out["prompts"] == 0 and out["teacher_reward"] is None


def _probe_file(run, round_, teacher, student, n=4):
    d = run / "fire" / f"round{round_}"
    d.mkdir(parents=True)
    (d / P.FILE).write_text(
        json.dumps(
            {
                "prompts": n,
                "routed_prompts": 10,
                "teacher_reward": teacher,
                "teacher_valid": 1.0,
                "student_reward": student,
            }
        )
    )


def test_report_row_per_round_and_says_when_the_teacher_is_no_better(tmp_path):
    _probe_file(tmp_path, 1, 0.6, 0.2)
    _probe_file(tmp_path, 2, 0.3, 0.3)
    _probe_file(tmp_path, 10, 0.1, 0.4)
    table = teacher_probe_table(tmp_path)
    assert [r[0] for r in table.rows] == ["round 1", "round 2", "round 10"]
    assert [r[-1] for r in table.rows] == ["+0.4000", "+0.0000", "-0.3000"]
    assert table.rows[0][1] == "4 of 10" and table.rows[0][2] == "0.6000" and table.rows[0][4] == "0.2000"
    assert "no better than the student on the routed prompts in round(s) 2, 10" in table.notes[-1]


def test_report_says_the_teacher_is_better_when_it_is_in_every_round(tmp_path):
    _probe_file(tmp_path, 1, 0.6, 0.2)
    assert "In every round the privileged teacher scores higher" in teacher_probe_table(tmp_path).notes[-1]
    assert teacher_probe_table(tmp_path / "none") is None
