"""The mechanism table: the privileged teacher's reward vs the student's on the prompts PSD was
applied to, one row per FIRE-VLA round, from each round's ``teacher_probe.json``
(:mod:`recipe.fire_vla.engine.training.probe`)."""

from __future__ import annotations

import json

from ..engine.training.probe import FILE
from ..files import read_jsonl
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
        rows.append(
            [
                f"round {r}",
                f"{p['prompts']} of {p['routed_prompts']}",
                f4(p["teacher_reward"]),
                f"{p['teacher_valid']:.2f}",
                f4(p["student_reward"]),
                f"{gap:+.4f}",
            ]
        )
        values.append(
            {
                "round": r,
                **{k: p[k] for k in ("prompts", "routed_prompts", "teacher_reward", "teacher_valid", "student_reward")},
                "gap": gap,
            }
        )
        if gap <= 0:
            worse.append(r)
    verdict = (
        "The teacher is no better than the student on the routed prompts in round(s) "
        f"{', '.join(map(str, worse))}: there PSD pulls the student toward answers that score no higher."
        if worse
        else "In every round the privileged teacher scores higher than the student on the prompts PSD was applied to."
    )
    return Table(
        "tab:teacher_probe",
        "Privileged teacher vs student on routed prompts (reward, Eq. 1)",
        [
            "FIRE-VLA",
            "prompts probed (of routed)",
            "teacher reward (greedy, c^T)",
            "teacher valid",
            "student reward (group mean)",
            "teacher - student",
        ],
        rows,
        values,
        [
            "Teacher: the round's frozen start policy, answering greedily from its privileged context; "
            "student: the mean reward of the G rollouts that routed the prompt (Eq. 4). A seeded sample "
            "of each round's routed prompts (trainer.teacher_probe_prompts).",
            verdict,
        ],
    )


def _round_metrics(run_dir) -> list[tuple[int, list[dict]]]:
    """``[(round, [metrics rows])]`` from each FIRE-VLA round's ``metrics.jsonl``."""
    return [(r, read_jsonl(p, null_as_nan=True)) for r, p in fire_rounds(run_dir, "metrics.jsonl")]


def _teacher_nll_values(r, lines: list) -> dict | None:
    """Round ``r``'s ``tab:teacher_nll`` values from its metrics lines; ``None`` when it logged no
    routed NLL."""
    priv = [x for row in lines for x in row.get("routed_nll_privileged", [])]
    plain = [x for row in lines for x in row.get("routed_nll_student", [])]
    if not priv:
        return None
    tokens = sum(row.get("psd_tokens", 0) for row in lines)
    capped = (
        sum(row.get("psd_capped_fraction", 0.0) * row.get("psd_tokens", 0) for row in lines) / tokens
        if tokens
        else float("nan")
    )
    halved = sum(p <= 0.5 * q for p, q in zip(priv, plain)) / len(priv)
    better = sum(p < q for p, q in zip(priv, plain)) / len(priv)
    return {
        "round": r,
        "routed_prompts": len(priv),
        "nll_privileged": sum(priv) / len(priv),
        "nll_student": sum(plain) / len(plain),
        "halved_fraction": halved,
        "better_fraction": better,
        "capped_fraction": capped,
        "psd_tokens": tokens,
    }


def _teacher_nll_verdict(values: list[dict]) -> str:
    """The rounds where the privileged context does not make the teacher know better, or that it does in all."""
    worse = [v["round"] for v in values if v["better_fraction"] < 0.5]
    weak = [v["round"] for v in values if v["halved_fraction"] < 0.8 and v["round"] not in worse]
    notes = []
    if worse:
        notes.append(
            f"In round(s) {', '.join(map(str, worse))} the privileged context raises the teacher's NLL of the "
            "true answer on most routed prompts: there the teacher knows less than the student, and PSD pulls "
            "the student toward it."
        )
    if weak:
        notes.append(
            f"In round(s) {', '.join(map(str, weak))} the privileged context halves the teacher's NLL on fewer "
            "than 80% of routed prompts: there the teacher knows little more than the student."
        )
    return " ".join(notes) or (
        "In every round the privileged context at least halves the teacher's NLL of the true "
        "answer on at least 80% of routed prompts: the teacher knows better where PSD applies it."
    )


def teacher_nll_table(run_dir) -> Table | None:
    """``tab:teacher_nll``: per round, the teacher's teacher-forced NLL of the true answer on every
    routed prompt under c^T and under c^S (logged per update by the trainer), the share of routed
    prompts where the privileged context at least halves it, and the share of routed answer tokens
    whose capped JSD sat at the cap (no gradient there). ``None`` when no round logged them."""
    rows, values = [], []
    for r, lines in _round_metrics(run_dir):
        v = _teacher_nll_values(r, lines)
        if v is None:
            continue
        values.append(v)
        rows.append(
            [
                f"round {r}",
                str(v["routed_prompts"]),
                f4(v["nll_privileged"]),
                f4(v["nll_student"]),
                f"{v['better_fraction']:.2f}",
                f"{v['halved_fraction']:.2f}",
                f"{v['capped_fraction']:.2f}",
            ]
        )
    if not rows:
        return None
    verdict = _teacher_nll_verdict(values)
    return Table(
        "tab:teacher_nll",
        "Teacher-forced NLL of the true answer on routed prompts (nats/token)",
        [
            "FIRE-VLA",
            "routed prompts",
            "NLL with c^T",
            "NLL with c^S",
            "c^T lower",
            "c^T <= half",
            "tokens at the JSD cap",
        ],
        rows,
        values,
        [
            "The round's frozen teacher, teacher-forced on the answer span of the task's SFT target, with its "
            "privileged context c^T and with the student's context c^S (same weights), on each update's routed "
            "prompts; JSD cap share: routed answer tokens whose capped JSD (Eq. 6) equals the cap.",
            verdict,
        ],
    )


def movement_table(run_dir) -> Table | None:
    """``tab:psd_movement``: per round, the routed prompts' student reward at the round's start and end
    (fresh G samples, fixed seeds) beside matched never-routed prompts, with the scene-clustered
    bootstrap interval of the difference in change (``psd_movement.json``, engine/training/probe.py)."""
    from ..engine.training.probe import MOVEMENT_FILE

    rows, values = [], []
    for r, p in fire_rounds(run_dir, MOVEMENT_FILE):
        m = json.loads(p.read_text())
        if not m.get("pairs"):
            rows.append([f"round {r}", "0", "", "", "", m.get("why", "")])
            values.append({"round": r, **m})
            continue
        rows.append(
            [
                f"round {r}",
                str(m["pairs"]),
                f"{f4(m['routed_start'])} -> {f4(m['routed_end'])}",
                f"{f4(m['control_start'])} -> {f4(m['control_end'])}",
                f"{m['difference']:+.4f} [{m['ci_low']:+.4f}, {m['ci_high']:+.4f}]",
                m["interpretation"],
            ]
        )
        values.append({"round": r, **{k: v for k, v in m.items() if k != "per_pair"}})
    if not rows:
        return None
    return Table(
        "tab:psd_movement",
        "Does PSD move the answers where it is applied? (student reward, Eq. 1)",
        [
            "FIRE-VLA",
            "routed prompts",
            "routed: start -> end",
            "matched never-routed: start -> end",
            "difference in change [95% CI]",
            "reading",
        ],
        rows,
        values,
        [
            "Student mean reward over G fresh samples (the rollout's temperature, one fixed seed at both ends) on "
            "the round's routed prompts and, for each, the never-routed prompt of the round with the nearest "
            "round-start reward. Difference: routed change minus matched change; scene-clustered paired "
            "bootstrap (pairs clustered by the routed prompt's scene). Routing is not random: the matched "
            "controls share the start reward, not every other property of a routed prompt."
        ],
    )
