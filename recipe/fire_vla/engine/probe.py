"""The mechanism in numbers: does the privileged teacher know better where PSD is applied?

At the end of a FIRE-VLA round the frozen teacher answers a seeded sample of the round's routed
prompts greedily, from its privileged context c^T (the student's prompt + ``<priv>`` the true future
``</priv>``, Eq. 5). Its reward (Eq. 1) is set beside the student's on the same prompts: the mean
reward of the group the student sampled there, the very statistic that routed it (Eq. 4). PSD only
helps when the first is higher; the report says which it was, round by round.

The routed prompts come from the round's ``metrics.jsonl`` (each update logs its routed prompt
ids and their group means), so a resumed round probes exactly what an uninterrupted one would.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .sequences import Sampling

FILE = "teacher_probe.json"


def routed_prompts(metrics_path: Path) -> dict[str, float]:
    """``{sample_id: student group reward mean}`` over the round's updates, in the order routed."""
    routed: dict[str, float] = {}
    for line in Path(metrics_path).read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            routed.update(zip(row.get("routed_prompt_ids", []), row.get("routed_reward_mean", [])))
    return routed


def probe_sample(routed: dict[str, float], n: int, seed: int) -> list[str]:
    """A seeded sample of ``n`` routed prompts (all of them when fewer), in the order routed."""
    ids = list(routed)
    keep = sorted(np.random.default_rng(seed).permutation(len(ids))[:n].tolist())
    return [ids[i] for i in keep]


def teacher_probe(workers, job, reward_hook, metrics_path: Path, n: int, seed: int, max_new_tokens: int) -> dict:
    """Greedy privileged answers of the teacher on ``n`` routed prompts of the round vs the student's
    group mean reward there; the returned dict is what ``teacher_probe.json`` holds."""
    routed = routed_prompts(metrics_path)
    ids = probe_sample(routed, n, seed)
    out = {"routed_prompts": len(routed), "prompts": len(ids), "sample_ids": ids,
           "teacher": "greedy, privileged context c^T", "student": "mean reward of its G rollouts (routing statistic)"}
    if not ids:
        return {**out, "teacher_reward": None, "teacher_valid": None, "student_reward": None, "per_prompt": []}
    by_id = {s.sample_id: s for s in job.samples}
    samples = [by_id[i] for i in ids]
    task = job.task
    messages = [task.teacher_context(s, task.student_context(s)) for s in samples]
    answers = workers.teacher_generate(messages, Sampling(temperature=0.0, max_new_tokens=max_new_tokens, seed=seed))
    reward = reward_hook([a.text for a in answers], [s.future.tolist() for s in samples])
    teacher = [float(x) for x in reward.scores]
    student = [routed[i] for i in ids]
    return {**out, "teacher_reward": float(np.mean(teacher)), "teacher_valid": float(reward.valid.float().mean()),
            "student_reward": float(np.mean(student)),
            "per_prompt": [{"sample_id": i, "teacher_reward": t, "student_reward": s, "teacher_answer": a.text}
                           for i, t, s, a in zip(ids, teacher, student, answers)]}
