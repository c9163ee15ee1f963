"""The mechanism table: the privileged teacher's reward vs the student's on the prompts PSD was
applied to, one row per FIRE-VLA round, from each round's ``teacher_probe.json``
(:mod:`recipe.fire_vla.engine.probe`)."""

from __future__ import annotations

import json

from ..engine.probe import FILE
from .curves import fire_rounds
from .tables import Table, f4


def probe_rounds(run_dir) -> list[tuple[int, dict]]:
    """``[(round, probe)]`` for every FIRE-VLA round that saved a probe, in round order."""
    return [(r, json.loads(p.read_text())) for r, p in fire_rounds(run_dir, FILE)]


def teacher_probe_table(run_dir) -> Table | None:
    """``tab:teacher_probe``; ``None`` when no round saved a probe. The note says, per round,
    whether the teacher answered better than the student where PSD applied it."""
    rounds = [(r, p) for r, p in probe_rounds(run_dir) if p["prompts"]]
    if not rounds:
        return None
    rows, values, worse = [], [], []
    for r, p in rounds:
        gap = p["teacher_reward"] - p["student_reward"]
        rows.append([f"round {r}", f"{p['prompts']} of {p['routed_prompts']}", f4(p["teacher_reward"]),
                     f"{p['teacher_valid']:.2f}", f4(p["student_reward"]), f"{gap:+.4f}"])
        values.append({"round": r, **{k: p[k] for k in ("prompts", "routed_prompts", "teacher_reward",
                                                         "teacher_valid", "student_reward")}, "gap": gap})
        if gap <= 0:
            worse.append(r)
    verdict = ("The teacher is no better than the student on the routed prompts in round(s) "
               f"{', '.join(map(str, worse))}: there PSD pulls the student toward answers that score no higher."
               if worse else "In every round the privileged teacher scores higher than the student on the "
                             "prompts PSD was applied to.")
    return Table("tab:teacher_probe", "Privileged teacher vs student on routed prompts (reward, Eq. 1)",
                 ["FIRE-VLA", "prompts probed (of routed)", "teacher reward (greedy, c^T)", "teacher valid",
                  "student reward (group mean)", "teacher - student"], rows, values,
                 ["Teacher: the round's frozen start policy, answering greedily from its privileged context; "
                  "student: the mean reward of the G rollouts that routed the prompt (Eq. 4). A seeded sample "
                  "of each round's routed prompts (trainer.teacher_probe_prompts).", verdict])
