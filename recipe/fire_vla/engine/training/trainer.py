"""The verl-style update loop: rollout -> reward -> advantage (+ route) -> teacher -> actor update.

One update = one global batch of ``prompts_per_update`` prompts x G responses and one
optimizer step. The three plugin hooks are chosen by name from config:
``task.reward`` (the reward hook's score function: ``trajectory``, ``reaching_3d``, ...),
``algorithm.advantage`` (advantage stage: ``grpo`` or ``fire_grpo`` with the Eq. 4 route) and
``algorithm.loss_terms`` (``[psd]`` adds Eq. 8's term). The loop never looks inside a sample
beyond ``sample_id`` and ``future`` (the ground truth handed to the reward); the job's message
builders come from the task.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from fire_plugin.hooks import ADVANTAGES, REWARD_HOOKS
from fire_plugin.psd import routed_answer_tokens
from fire_plugin.settings import FireSettings

from ...config import JobConfig
from ...files import atomic_write_json
from ...saved_config import RESUMES_FILE, check_resume, finished_job, not_read_by, record_changes, save_config
from ...tasks import Task
from ..checkpoints import weights
from ..checkpoints.resume import resolve_resume
from ..models.model_card import rl_card
from ..sampling.sequences import Sampling, answer_mask_of, group_prompts, response_budget
from .probe import RoundProbes
from .schedule import derive_seed, num_updates
from .tracking import MetricsLog

logger = logging.getLogger(__name__)

#: derive_seed offset of an update's random route draw (algorithm.route=random), apart from its rollout seeds
ROUTE_SEED = 50_021


@dataclass(kw_only=True)
class Job:
    """What one training launch does: which prompts, from which weights, with which teacher; the
    task (built once per launch) turns its samples into prompts, teacher contexts and targets."""

    name: str  # "grpo" or "fire/round1", ...
    out_dir: Path
    task: Task
    samples: list  # prompt samples (.sample_id, .future = ground truth [T, D], ...)
    init_path: str  # round-start weights (HF dir)
    teacher_path: str | None  # frozen round-start copy; None for GRPO
    shuffle_seed: int
    provenance: dict = field(default_factory=dict)


def update_order(num_samples: int, prompts_per_update: int, updates: int, seed: int) -> np.ndarray:
    """Seeded shuffle without replacement; one epoch = every prompt once (App. B schedule)."""
    order = np.random.default_rng(seed).permutation(num_samples)
    return order[: updates * prompts_per_update].reshape(updates, prompts_per_update)


class Trainer:
    def __init__(self, cfg: JobConfig, job: Job, workers_factory=None):
        self.cfg, self.job = cfg, job
        alg = cfg.algorithm
        self.G = alg.group_size
        self.P = cfg.trainer.prompts_per_update
        self.updates = num_updates(cfg.trainer, len(job.samples))
        self.order = update_order(len(job.samples), self.P, self.updates, job.shuffle_seed)
        self.reward_hook = REWARD_HOOKS.get("score_function")(job.task.reward)
        self.adv_hook = ADVANTAGES.get(alg.advantage)(FireSettings.of(alg))
        self.uses_teacher = bool(alg.loss_terms)
        if self.uses_teacher and job.teacher_path is None:
            raise ValueError(f"{job.name}: algorithm.loss_terms={alg.loss_terms} needs a teacher checkpoint")
        self.workers_factory = workers_factory
        self.probes = RoundProbes.of(cfg, job, self.reward_hook, self.G, self.privileged_teacher, self.uses_teacher)

    # ---- one update ------------------------------------------------------------------------

    def _rollout(self, workers, samples, step: int):
        messages, forbidden = group_prompts(self.job.task, samples, self.G)
        roll = self.cfg.rollout
        sampling = Sampling(
            temperature=roll.temperature,
            top_p=roll.top_p,
            max_new_tokens=roll.max_response_tokens,
            seed=derive_seed(self.cfg.trainer.seed, step=step),
        )
        chunk = roll.batch_size or len(messages)  # 0: each rank generates its whole share in one call
        return messages, forbidden, workers.generate(messages, sampling, chunk, forbidden=forbidden)

    def _teacher_rows(self, workers, samples, messages, responses, answer_masks, routed_resp, routed_groups):
        """``(teacher top-k by response index, mechanism metrics)``: the frozen teacher's top-k on every
        routed response with an answer span, and this update's routed-answer NLL; both empty when no
        group is routed or no loss term needs the teacher."""
        teacher_out, mechanism = {}, {}
        if self.uses_teacher and routed_groups:
            idx = [i for i in range(len(responses)) if routed_resp[i] and answer_masks[i].any()]
            t_msgs = [self.teacher_messages(samples[i // self.G], messages[i]) for i in idx]
            tops = workers.teacher_topk(
                t_msgs,
                [responses[i].token_ids for i in idx],
                [answer_masks[i] for i in idx],
                self.cfg.trainer.micro_batch_size,
                privileged=self.privileged_teacher,
            )
            teacher_out = dict(zip(idx, tops))
            t_mech = time.perf_counter()
            mechanism = self.routed_answer_nll(workers, [samples[g] for g in routed_groups])
            mechanism["time_mechanism_s"] = time.perf_counter() - t_mech
        return teacher_out, mechanism

    def _update_items(self, messages, forbidden, responses, answer_masks, routed_resp, adv, teacher_out) -> list:
        """The actor update's items, one per response, with the teacher's rows on routed ones."""
        k = self.cfg.algorithm.top_k
        no_tokens = (torch.zeros((0, k), dtype=torch.long), torch.zeros((0, k)))
        items = []
        for i, r in enumerate(responses):
            routed = self.uses_teacher and bool(routed_resp[i])
            # a routed response without a usable span has N_ig = 0: no teacher rows (Eq. 7)
            top = teacher_out.get(i, no_tokens) if routed else (None, None)
            items.append(
                {
                    "messages": messages[i],
                    "forbidden": forbidden[i],
                    "response_ids": r.token_ids,
                    "advantage": float(adv.advantages.view(-1)[i]),
                    "answer_mask": answer_masks[i],
                    "routed": routed,
                    "group_id": i // self.G,
                    "teacher_ids": top[0],
                    "teacher_logprobs": top[1],
                }
            )
        return items

    def step(self, workers, step: int) -> dict:
        t0 = time.perf_counter()
        samples = [self.job.samples[i] for i in self.order[step]]
        messages, forbidden, responses = self._rollout(workers, samples, step)
        t_gen = time.perf_counter()
        gts = [s.future.tolist() for s in samples for _ in range(self.G)]
        reward = self.reward_hook([r.text for r in responses], gts)
        rewards, valid = reward.scores.view(self.P, self.G), reward.valid.view(self.P, self.G)
        # route=random draws its groups from a seed of this update's own (a resume draws the same)
        adv = self.adv_hook(rewards, valid, seed=derive_seed(self.cfg.trainer.seed, step=step, offset=ROUTE_SEED))
        t_rew = time.perf_counter()
        answer_masks = [r.answer_mask for r in responses]
        routed_resp = adv.routed.repeat_interleave(self.G)
        routed_groups = adv.routed.nonzero().flatten().tolist()
        teacher_out, mechanism = self._teacher_rows(
            workers, samples, messages, responses, answer_masks, routed_resp, routed_groups
        )
        t_teach = time.perf_counter()
        items = self._update_items(messages, forbidden, responses, answer_masks, routed_resp, adv, teacher_out)
        totals = {
            "response_tokens": sum(len(r.token_ids) for r in responses),
            "psd_tokens": routed_answer_tokens([it["answer_mask"] for it in items], [it["routed"] for it in items]),
        }
        actor = workers.update(items, totals, self.cfg.trainer.micro_batch_size)
        t_upd = time.perf_counter()
        l2 = [x for x in reward.extras.get("l2", []) if x == x]
        return {
            "reward_mean": float(rewards.mean()),
            "valid_fraction": float(valid.float().mean()),
            "mean_l2": float(np.mean(l2)) if l2 else float("nan"),
            "routed_groups": int(adv.routed.sum()),
            "routed_responses": int(routed_resp.sum()),
            **actor,  # then the global counts of the whole batch, never one rank's share
            "psd_tokens": totals["psd_tokens"],
            "response_tokens": totals["response_tokens"],
            "tokens_per_s": totals["response_tokens"] / max(1e-9, t_upd - t0),
            "time_generate_s": t_gen - t0,
            "time_reward_s": t_rew - t_gen,
            "time_teacher_s": t_teach - t_rew,
            "time_update_s": t_upd - t_teach,
            "time_total_s": t_upd - t0,
            "prompt_ids": [s.sample_id for s in samples],
            # what the teacher probe (probe.py) reads back at the round's end, resumed or not
            "routed_prompt_ids": [samples[g].sample_id for g in routed_groups],
            "routed_reward_mean": [float(rewards[g].mean()) for g in routed_groups],
            # the routed groups' answers and rewards, for the report's picture of the mechanism
            "routed_answers": [[r.text for r in responses[g * self.G : (g + 1) * self.G]] for g in routed_groups],
            "routed_rewards": [[float(x) for x in rewards[g]] for g in routed_groups],
            **mechanism,
        }

    @property
    def privileged_teacher(self) -> bool:
        """Whether the teacher reads c^T (the paper) or, under ``algorithm.teacher_context=student``,
        the student's own c^S (the noisy-teacher control: same weights, no hidden future)."""
        return self.cfg.algorithm.teacher_context == "privileged"

    def teacher_messages(self, sample, student_messages: list) -> list:
        """The teacher's context for one prompt (Eq. 5's c^T, or c^S under the control)."""
        return self.job.task.teacher_context(sample, student_messages) if self.privileged_teacher else student_messages

    def routed_answer_nll(self, workers, samples) -> dict:
        """The mechanism, per update: the teacher's teacher-forced NLL (nats/token) of the true answer
        (the answer span of the task's SFT target) on this update's routed prompts, under c^T and under
        c^S with the same weights. PSD can only help where the first is well below the second."""
        from .sft import target_ids

        tok = self.tokenizer
        student = [self.job.task.student_context(s) for s in samples]
        targets = [target_ids(tok, self.job.task.sft_target(s)) for s in samples]
        masks = [answer_mask_of(tok, t) for t in targets]
        micro = self.cfg.trainer.micro_batch_size
        priv = workers.teacher_answer_nll(
            [self.job.task.teacher_context(s, m) for s, m in zip(samples, student)],
            targets,
            masks,
            micro,
            privileged=True,
        )
        plain = workers.teacher_answer_nll(student, targets, masks, micro, privileged=False)
        return {
            "teacher_nll_privileged": float(np.mean(priv)),
            "teacher_nll_student": float(np.mean(plain)),
            "teacher_nll_halved_fraction": float(np.mean([p <= 0.5 * q for p, q in zip(priv, plain)])),
            "routed_nll_privileged": priv,
            "routed_nll_student": plain,
        }

    @property
    def tokenizer(self):
        if getattr(self, "_tokenizer", None) is None:
            from ..models.model import load_tokenizer

            self._tokenizer = load_tokenizer(self.job.init_path)
        return self._tokenizer

    def check_response_budget(self) -> dict:
        """Warn when ``rollout.max_response_tokens`` cannot hold this job's answers (see
        ``sequences.response_budget``), measured with the start checkpoint's tokenizer."""
        from ..models.model import load_tokenizer

        targets = [self.job.task.sft_target(s) for s in self.job.samples]
        return response_budget(
            load_tokenizer(self.job.init_path),
            [s.future for s in self.job.samples],
            self.cfg.rollout.max_response_tokens,
            self.job.name,
            targets,
        )

    # ---- the loop --------------------------------------------------------------------------

    def run(self) -> dict:
        from ..workers.group import WorkerGroup

        out, final = self.job.out_dir, self.job.out_dir / "model"
        out.mkdir(parents=True, exist_ok=True)
        finished = weights.trusted_summary(out / "done.json", final, "final_weights_sha256")
        if (summary := finished_job(out, self.cfg, finished, self.job.name, not_read_by(self.cfg))) is not None:
            return summary
        resume = self._checked_start(out)
        factory = self.workers_factory or WorkerGroup
        workers = factory(self.cfg, self.job.init_path, self.updates, self.job.teacher_path)
        log, disk = MetricsLog.of_job(self.cfg, out, self.job.name), {}
        try:  # whatever fails below, the workers (and the Ray cluster they started) are shut down
            start, totals = self._resume_point(workers, log, resume)
            start_rewards = self.probes.start(workers, start)
            self._train(workers, log, start, totals, disk)
            probe = self.probes.teacher(workers, log.path)
            movement = self.probes.movement(workers, log.path, start_rewards)
            job = self.job
            card = rl_card(
                self.cfg,
                final,
                job.name,
                job.init_path,
                job.teacher_path,
                len(job.samples),
                self.updates,
                log.rows(),
                totals,
            )
            workers.save_merged(str(final), card)
            disk["model_bytes"] = weights.dir_bytes(final)
        finally:
            log.close()
            workers.shutdown()
        summary = self._summary(final, totals, disk, probe, movement)
        atomic_write_json(out / "done.json", summary)
        return summary

    def _checked_start(self, out: Path) -> Path | None:
        """Before any worker: the start and teacher directories are models, a resume continues the run
        it resumes (same settings, the watch-only changes recorded), and the job's config is saved.
        Returns the checkpoint to resume from, or None."""
        from ..models.model import check_model_dir

        for path in dict.fromkeys(p for p in (self.job.init_path, self.job.teacher_path) if p):
            check_model_dir(path)  # here, in seconds, not inside a worker after minutes of building
        resume = resolve_resume(out / "checkpoints", self.cfg.trainer.resume)
        if resume is not None:  # the run it resumes is the run it continues: same settings (saved_config.check_resume)
            where = f"{self.job.name}: resuming from {resume}"
            changed = check_resume(out / "config.json", self.cfg, where, ignore=not_read_by(self.cfg))
            if changed:
                record_changes(out, {"checkpoint": str(resume), "changed": changed})
                print(
                    f"{self.job.name}: resuming with changed {', '.join(changed)} (recorded in {out / RESUMES_FILE})",
                    flush=True,
                )
        save_config(self.cfg, out)  # only for a job that runs: a finished job keeps the config it ran with
        self.check_response_budget()
        return resume

    def _resume_point(self, workers, log: MetricsLog, resume: Path | None) -> tuple[int, dict]:
        """``(first update, running totals)``: the checkpoint's, or 0 with the log emptied."""
        start, totals = 0, {"routed_groups": 0, "routed_responses": 0}
        if resume is not None:
            extra = workers.load(str(resume))
            start, totals = extra["update"], extra["totals"]
            if start:
                logger.info("%s: resuming from %s at update %d", self.job.name, resume, start)
        elif log.path.exists() and log.path.stat().st_size:
            why = (
                "trainer.resume=never"
                if self.cfg.trainer.resume == "never"
                else f"no intact checkpoint under {self.job.out_dir / 'checkpoints'}"
            )
            logger.warning("%s: %s: restarting from update 0 (%s emptied)", self.job.name, why, log.path)
        log.truncate_after(start - 1)
        return start, totals

    def _train(self, workers, log: MetricsLog, start: int, totals: dict, disk: dict) -> None:
        """Updates ``start`` .. the last, each logged; the training state saved every
        ``trainer.save_every`` updates and after the last (``totals`` and ``disk`` updated in place)."""
        save_every, keep = self.cfg.trainer.save_every, self.cfg.trainer.keep_checkpoints
        bar = tqdm(
            range(start, self.updates),
            initial=start,
            total=self.updates,
            desc=self.job.name,
            dynamic_ncols=True,
            disable=not log.console,
        )
        for step in bar:
            metrics = self.step(workers, step)
            totals["routed_groups"] += metrics["routed_groups"]
            totals["routed_responses"] += metrics["routed_responses"]
            log.write(step, metrics)
            bar.set_postfix(
                reward=f"{metrics['reward_mean']:.3f}",
                valid=f"{metrics['valid_fraction']:.2f}",
                routed=metrics["routed_groups"],
            )
            done = step + 1
            if done == self.updates or (save_every and done % save_every == 0):
                saved = workers.save(
                    str(self.job.out_dir / "checkpoints"), done, {"update": done, "totals": totals}, keep
                )
                disk["checkpoint_bytes"] = weights.dir_bytes(saved)
                print(
                    f"{self.job.name}: training state {saved}: {disk['checkpoint_bytes'] / 1e9:.2f} GB "
                    f"(the newest {keep} kept: trainer.keep_checkpoints)",
                    flush=True,
                )

    def _summary(self, final: Path, totals: dict, disk: dict, probe, movement) -> dict:
        """``done.json``: what ran, on which weights, in which prompt order, and what it measured."""
        job = self.job
        return {
            "job": job.name,
            "reward": self.cfg.task.reward,
            "updates": self.updates,
            "prompts": len(job.samples),
            "rollouts": self.updates * self.P * self.G,
            **totals,
            "init_weights_sha256": weights.dir_weights_hash(job.init_path),
            "teacher_weights_sha256": weights.dir_weights_hash(job.teacher_path) if job.teacher_path else None,
            "final_weights_sha256": weights.dir_weights_hash(final),
            "prompt_ids_in_order": [[job.samples[i].sample_id for i in row] for row in self.order],
            **disk,
            **({"teacher_probe": probe} if probe else {}),
            **({"psd_movement": {k: v for k, v in movement.items() if k != "per_pair"}} if movement else {}),
            **job.provenance,
        }
