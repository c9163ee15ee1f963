"""The mechanism, drawn: for a few routed prompts of each FIRE-VLA round, the front image beside one
bird's-eye panel with the student's G answers when the prompt was routed, the frozen teacher's greedy
answer from its privileged context c^T, and the truth, each with its reward (the report's
``fig:mechanism``). The student's answers are the ones its update logged (``routed_answers`` in the
round's metrics.jsonl), the teacher's the round's teacher probe (``teacher_probe.json``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fire_plugin.trajectory import parse_waypoints

from ..files import atomic_savefig, read_json, read_jsonl
from ..layout import RunLayout

#: routed prompts drawn per round
PER_ROUND = 3


def mechanism_examples(root: Path, per_round: int = PER_ROUND) -> list[dict]:
    """Per round, its first ``per_round`` probed prompts: ``{round, sample_id, teacher_answer,
    teacher_reward, student_answers, student_rewards}`` (the student's answers of the last update that
    routed it); none for a round without a probe or without logged answers."""
    layout, out = RunLayout(root), []
    jobs = [p for p in layout.root.glob("fire/round*") if p.is_dir() and p.name[5:].isdigit()]  # not rounds.json
    for job in sorted(jobs, key=lambda p: int(p.name[5:])):
        probe, metrics = job / "teacher_probe.json", job / "metrics.jsonl"
        if not (probe.exists() and metrics.exists()):
            continue
        answers = {}
        for row in read_jsonl(metrics):
            for sid, texts, rewards in zip(
                row.get("routed_prompt_ids", []), row.get("routed_answers", []), row.get("routed_rewards", [])
            ):
                answers[sid] = (texts, rewards)
        shown = 0
        for p in read_json(probe).get("per_prompt", []):
            if p["sample_id"] in answers and shown < per_round:
                texts, rewards = answers[p["sample_id"]]
                out.append(
                    {
                        "round": int(job.name[5:]),
                        "sample_id": p["sample_id"],
                        "teacher_answer": p["teacher_answer"],
                        "teacher_reward": p["teacher_reward"],
                        "student_answers": texts,
                        "student_rewards": rewards,
                    }
                )
                shown += 1
    return out


def mechanism_figure(examples: list[dict], records: dict, out_png: Path, num_points: int, dim: int) -> bool:
    """One row per example: the front image, then the BEV (x forward up, y left drawn left) with the
    truth, the student's answers (thin) and the teacher's (thick), each labelled with its reward.
    ``records``: ``{sample_id: sample}`` (its image and future). False (nothing written) without examples."""
    rows = [e for e in examples if e["sample_id"] in records]
    if not rows:
        return False
    fig = Figure(figsize=(7.0, 3.3 * len(rows)))
    axes = fig.subplots(len(rows), 2, squeeze=False)
    for (front, bev), ex in zip(axes, rows):
        sample = records[ex["sample_id"]]
        front.imshow(np.asarray(sample.load_image()))
        front.set_title(f"round {ex['round']}: {ex['sample_id']}", fontsize=8)
        front.axis("off")
        truth = np.asarray(sample.future)[:, :2]
        bev.plot(-truth[:, 1], truth[:, 0], "k-o", ms=3, lw=2, label="truth")
        for text, reward in zip(ex["student_answers"], ex["student_rewards"]):
            pts = parse_waypoints(text, num_points, dim)
            if pts is not None:
                bev.plot(-pts[:, 1], pts[:, 0], "-", color="tab:blue", alpha=0.6, lw=1, label=f"student {reward:.2f}")
            else:
                bev.plot([], [], "-", color="tab:blue", alpha=0.6, label=f"student {reward:.2f} (invalid)")
        pts = parse_waypoints(ex["teacher_answer"], num_points, dim)
        label = f"teacher c^T {ex['teacher_reward']:.2f}" + ("" if pts is not None else " (invalid)")
        if pts is not None:
            bev.plot(-pts[:, 1], pts[:, 0], "-s", color="tab:red", ms=3, lw=2, label=label)
        else:
            bev.plot([], [], "-s", color="tab:red", label=label)
        bev.plot([0], [0], "k^", ms=6)
        bev.set_aspect("equal", adjustable="datalim")
        bev.set_xlabel("-y (m, left is left)", fontsize=7)
        bev.set_ylabel("x forward (m)", fontsize=7)
        bev.tick_params(labelsize=6)
        bev.legend(fontsize=6, loc="best")
    fig.tight_layout()
    atomic_savefig(fig, out_png, dpi=100)
    return True
