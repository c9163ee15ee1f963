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

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...config import JobConfig
from ...files import atomic_write_json, read_json, read_jsonl

if TYPE_CHECKING:
    from ..sampling.sequences import Sampling

FILE = "teacher_probe.json"


def routed_prompts(metrics_path: Path) -> dict[str, float]:
    """``{sample_id: student group reward mean}`` over the round's updates, in the order routed."""
    routed: dict[str, float] = {}
    for row in read_jsonl(metrics_path, null_as_nan=True):
        routed.update(zip(row.get("routed_prompt_ids", []), row.get("routed_reward_mean", [])))
    return routed


def probe_sample(routed: dict[str, float], n: int, seed: int) -> list[str]:
    """A seeded sample of ``n`` routed prompts (all of them when fewer), in the order routed."""
    ids = list(routed)
    keep = sorted(np.random.default_rng(seed).permutation(len(ids))[:n].tolist())
    return [ids[i] for i in keep]


def teacher_probe(
    workers, job, reward_hook, metrics_path: Path, n: int, seed: int, max_new_tokens: int, privileged: bool = True
) -> dict:
    """Greedy answers of the teacher on ``n`` routed prompts of the round, from the context it trains
    with (c^T; c^S under ``algorithm.teacher_context=student``), vs the student's group mean reward
    there; the returned dict is what ``teacher_probe.json`` holds."""
    from ..sampling.sequences import Sampling  # here: the report reads this module's file names only

    routed = routed_prompts(metrics_path)
    ids = probe_sample(routed, n, seed)
    context = "privileged context c^T" if privileged else "student context c^S"
    out = {
        "routed_prompts": len(routed),
        "prompts": len(ids),
        "sample_ids": ids,
        "teacher": f"greedy, {context}",
        "student": "mean reward of its G rollouts (routing statistic)",
    }
    if not ids:
        return {**out, "teacher_reward": None, "teacher_valid": None, "student_reward": None, "per_prompt": []}
    by_id = {s.sample_id: s for s in job.samples}
    samples = [by_id[i] for i in ids]
    task = job.task
    messages = [
        task.teacher_context(s, task.student_context(s)) if privileged else task.student_context(s) for s in samples
    ]
    answers = workers.teacher_generate(
        messages, Sampling(temperature=0.0, max_new_tokens=max_new_tokens, seed=seed), privileged=privileged
    )
    reward = reward_hook([a.text for a in answers], [s.future.tolist() for s in samples])
    teacher = [float(x) for x in reward.scores]
    student = [routed[i] for i in ids]
    return {
        **out,
        "teacher_reward": float(np.mean(teacher)),
        "teacher_valid": float(reward.valid.float().mean()),
        "student_reward": float(np.mean(student)),
        "per_prompt": [
            {"sample_id": i, "teacher_reward": t, "student_reward": s, "teacher_answer": a.text}
            for i, t, s, a in zip(ids, teacher, student, answers)
        ],
    }


# ---- does PSD move the answers where it is applied? --------------------------------------------

START_FILE = "round_start_rewards.json"
MOVEMENT_FILE = "psd_movement.json"


def prompt_rewards(workers, job, reward_hook, group_size: int, sampling: Sampling, world_size: int = 1) -> dict:
    """``{sample_id: mean reward of group_size fresh samples}`` of the current student on the job's
    prompts (the first ``n`` whose ``n x group_size`` responses split evenly over the actor ranks)."""
    from ..sampling.sequences import group_prompts

    n = len(job.samples)
    while n and (n * group_size) % world_size:
        n -= 1
    samples = job.samples[:n]
    messages, forbidden = group_prompts(job.task, samples, group_size)
    responses = workers.generate(messages, sampling, len(messages), forbidden=forbidden)
    reward = reward_hook([r.text for r in responses], [s.future.tolist() for s in samples for _ in range(group_size)])
    means = reward.scores.view(n, group_size).mean(dim=1)
    return {s.sample_id: float(m) for s, m in zip(samples, means)}


def matched_controls(start: dict, routed: list[str]) -> list[str]:
    """For each routed prompt (in order), the never-routed prompt whose round-start reward is nearest
    (ties: the first in ``start``'s order), without replacement while any are left."""
    pool = [i for i in start if i not in set(routed)]
    left, out = list(pool), []
    for r in routed:
        candidates = left or pool
        best = min(candidates, key=lambda i: abs(start[i] - start[r]))
        out.append(best)
        if left:
            left.remove(best)
    return out


def psd_movement(start: dict, end: dict, routed: list[str], scene_of: dict, n_boot: int, seed: int) -> dict:
    """Per routed prompt its reward change over the round (``end - start``: fresh samples, the same
    seeds at both ends), beside the change of a never-routed prompt matched on start reward
    (:func:`matched_controls`: routed prompts were picked for low rewards, which regress upward
    on their own). The difference of the mean changes gets fire_plugin's scene-clustered paired
    bootstrap, each (routed, control) pair clustered by the routed prompt's scene."""
    from fire_plugin.bootstrap import SampleMean, clustered_paired_bootstrap

    routed = [i for i in routed if i in start and i in end]
    if not routed or len(routed) == len(start):
        return {
            "pairs": 0,
            "why": "no routed prompt measured at both ends"
            if not routed
            else "every prompt was routed: nothing to match",
        }
    controls = matched_controls(start, routed)
    moved = np.array([end[i] - start[i] for i in routed])
    control = np.array([end[i] - start[i] for i in controls])
    boot = clustered_paired_bootstrap(
        SampleMean("change", better="higher"),
        {"change": moved},
        {"change": control},
        [scene_of[i] for i in routed],
        n_boot=n_boot,
        seed=seed,
        names=("routed", "matched never-routed"),
    )
    return {
        "pairs": len(routed),
        "distinct_controls": len(set(controls)),
        "routed_start": float(np.mean([start[i] for i in routed])),
        "routed_end": float(np.mean([end[i] for i in routed])),
        "control_start": float(np.mean([start[i] for i in controls])),
        "control_end": float(np.mean([end[i] for i in controls])),
        "difference": boot.delta,
        "ci_low": boot.ci_low,
        "ci_high": boot.ci_high,
        "interpretation": boot.interpretation,
        "n_boot": n_boot,
        "per_pair": [
            {"routed": r, "control": c, "routed_change": float(a), "control_change": float(b)}
            for r, c, a, b in zip(routed, controls, moved, control)
        ],
    }


# ---- the round's measurements, around its training ----------------------------------------------

#: derive_seed offset of the round-start and round-end student samples (:func:`prompt_rewards`)
MOVEMENT_SEED = 60_013


@dataclass(frozen=True)
class RoundProbes:
    """A FIRE round's measurements around its training, ``on`` when the job trains with its teacher
    and ``trainer.teacher_probe_prompts`` > 0 (:meth:`of`): the student's rewards on the round's
    prompts at its start (:meth:`start`), the teacher probe (:meth:`teacher`) and the same rewards
    again at its end with the routed prompts' change beside matched never-routed ones
    (:meth:`movement`). Each is printed and saved in the job dir."""

    cfg: JobConfig
    job: Any  # trainer.Job
    reward_hook: Any
    group_size: int
    privileged: bool  # the teacher reads c^T (the paper), else c^S (algorithm.teacher_context=student)
    on: bool

    @classmethod
    def of(cls, cfg: JobConfig, job, reward_hook, group_size: int, privileged: bool, uses_teacher: bool):
        """The probes of a job whose trainer ``uses_teacher`` (its loss has PSD terms)."""
        on = uses_teacher and bool(cfg.trainer.teacher_probe_prompts)
        return cls(cfg, job, reward_hook, group_size, privileged, on)

    def sampling(self) -> Sampling:
        """The rollout's own sampling with one fixed seed, the same at the round's start and end."""
        from ..sampling.sequences import Sampling
        from .schedule import derive_seed

        roll = self.cfg.rollout
        return Sampling(
            temperature=roll.temperature,
            top_p=roll.top_p,
            max_new_tokens=roll.max_response_tokens,
            seed=derive_seed(self.job.shuffle_seed, offset=MOVEMENT_SEED),
        )

    def _rewards(self, workers) -> dict:
        return prompt_rewards(
            workers, self.job, self.reward_hook, self.group_size, self.sampling(), self.cfg.trainer.world_size
        )

    def start(self, workers, start: int) -> dict | None:
        """The student's mean reward over G fresh samples on every round prompt before the first
        update, saved, so that a resumed round compares with them. None when off, or lost (resumed
        past update 0 without the file)."""
        if not self.on:
            return None
        path = self.job.out_dir / START_FILE
        if start:
            return read_json(path) if path.exists() else None
        t0 = time.perf_counter()
        rewards = self._rewards(workers)
        atomic_write_json(path, rewards)
        print(
            f"{self.job.name}: round-start rewards of {len(rewards)} prompts x {self.group_size} samples in "
            f"{time.perf_counter() - t0:.1f} s ({path.name})",
            flush=True,
        )
        return rewards

    def teacher(self, workers, metrics_path: Path) -> dict | None:
        """The frozen teacher's greedy answers on a seeded sample of the round's routed prompts vs the
        student's reward there (:func:`teacher_probe`)."""
        if not self.on:
            return None
        probe = teacher_probe(
            workers,
            self.job,
            self.reward_hook,
            metrics_path,
            self.cfg.trainer.teacher_probe_prompts,
            self.job.shuffle_seed,
            self.cfg.rollout.max_response_tokens,
            privileged=self.privileged,
        )
        atomic_write_json(self.job.out_dir / FILE, probe)
        if probe["prompts"]:
            print(
                f"{self.job.name}: teacher probe on {probe['prompts']} of {probe['routed_prompts']} routed "
                f"prompts: teacher (greedy, privileged) reward {probe['teacher_reward']:.3f} "
                f"(valid {probe['teacher_valid']:.2f}), student mean reward {probe['student_reward']:.3f}",
                flush=True,
            )
        return probe

    def movement(self, workers, metrics_path: Path, start_rewards: dict | None) -> dict | None:
        """At the round's end: the start's measurement again, and the routed prompts' change beside
        matched never-routed ones (:func:`psd_movement`)."""
        if not self.on:
            return None
        if start_rewards is None:
            movement = {"pairs": 0, "why": "the round resumed past update 0 without its round-start rewards"}
        else:
            t0 = time.perf_counter()
            end = self._rewards(workers)
            movement = psd_movement(
                start_rewards,
                end,
                list(routed_prompts(metrics_path)),
                {s.sample_id: s.scene_id for s in self.job.samples},
                n_boot=self.cfg.eval.n_boot,
                seed=self.cfg.eval.seed,
            )
            movement["end_seconds"] = time.perf_counter() - t0
        atomic_write_json(self.job.out_dir / MOVEMENT_FILE, movement)
        if movement["pairs"]:
            print(
                f"{self.job.name}: reward change over the round, {movement['pairs']} routed prompts "
                f"{movement['routed_end'] - movement['routed_start']:+.4f} vs matched never-routed "
                f"{movement['control_end'] - movement['control_start']:+.4f}: difference {movement['difference']:+.4f} "
                f"[{movement['ci_low']:+.4f}, {movement['ci_high']:+.4f}] ({movement['interpretation']})",
                flush=True,
            )
        return movement
