"""Ray orchestration: the actor worker group (N FSDP2 ranks) and the teacher role."""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Sequence

from ...config import JobConfig
from ...errors import WorkerTimeoutError
from ..models.memory import check_job_memory
from ..sampling.sequences import Sampling
from .actor import SUMMED, TOKEN_MEANS, ActorWorker, rollout_backend
from .cluster import init_ray, place_roles, preloads, role_threads, shutdown_ray
from .dist import rendezvous_file, resolve_device
from .roles import ActorRole, TeacherRole
from .teacher import TeacherWorker


def _split(items: Sequence, parts: int) -> list[list]:
    if len(items) % parts:
        raise ValueError(f"{len(items)} items cannot be split evenly over {parts} actor ranks")
    size = len(items) // parts
    return [list(items[i * size : (i + 1) * size]) for i in range(parts)]


SLOWEST = ("actor_fwd_bwd_s", "actor_optimizer_s", "update_s")  # ranks run in parallel


def merge_rank_metrics(results: Sequence[dict]) -> dict:
    """One update's metrics over all actor ranks: totals summed, token means weighted by each
    rank's tokens, timings the slowest rank's; the rest (grad_norm, lr: equal on every rank) rank 0's."""
    merged = dict(results[0])
    for key in SUMMED:
        if key in merged:
            merged[key] = sum(r[key] for r in results)
    for key, weight in TOKEN_MEANS.items():
        if key in merged and weight in merged:
            total = sum(r[weight] for r in results)
            merged[key] = sum(r[key] * r[weight] for r in results) / total if total else 0.0
    for key in SLOWEST:
        if key in merged:
            merged[key] = max(r[key] for r in results)
    return merged


class WorkerGroup:
    """N actor ranks (``trainer.world_size``) plus an optional teacher, as Ray actors."""

    def __init__(self, cfg: JobConfig, model_path: str, total_steps: int, teacher_path: str | None):
        self.world_size = cfg.trainer.world_size
        self.backend = rollout_backend(cfg.rollout, self.world_size)  # fail here, not inside a Ray actor
        self.last_times: dict[str, float] = {}  # worker-side seconds of this update's stages
        self.timeout_s = cfg.trainer.worker_timeout_s
        # one checkpoint staging name per job launch, shared by its ranks (checkpoint.save_training_state)
        self.writer = f"{os.getpid()}-{secrets.token_hex(4)}"
        gpu = resolve_device(cfg.trainer.device) == "cuda"
        if gpu:  # before any actor: a plan that cannot fit fails here, not as an OOM inside a worker
            check_job_memory(cfg, model_path, bool(teacher_path))
        n_roles = self.world_size + (1 if teacher_path else 0)
        threads, teacher_threads = role_threads(self.world_size)
        # Ray is up already when the entry started it (cluster.job_cluster, whose owner shuts it
        # down); started here, it prestarts one worker per role, as there.
        self.owns_ray = init_ray(
            num_cpus=n_roles,
            object_store_mb=cfg.trainer.object_store_mb,
            address=cfg.trainer.ray_address,
            preload=preloads(cfg.trainer.device),
        )
        import ray  # after init_ray: the first import decides whether Ray stays on loopback

        self.actors, self.teacher, self.placement = [], None, None
        self.rendezvous = rendezvous_file()
        try:  # a failed or interrupted start still stops what it started
            self.placement, actor_opts, teacher_opts = place_roles(self.world_size, bool(teacher_path), gpu)
            actor_cls = ray.remote(ActorWorker)
            self.actors = [
                actor_cls.options(**opts).remote(
                    ActorRole.of(cfg), rank, self.world_size, self.rendezvous, model_path, total_steps, threads=threads
                )
                for rank, opts in enumerate(actor_opts)
            ]
            if teacher_path:  # on rank 0's GPU (place_roles)
                self.teacher = (
                    ray.remote(TeacherWorker)
                    .options(**teacher_opts)
                    .remote(TeacherRole.of(cfg), teacher_path, threads=teacher_threads)
                )
            self._answers([a.ping.remote() for a in self.actors], "start-up (loading the model)")
        except BaseException:
            self.shutdown()
            raise

    def generate(self, messages: Sequence, sampling: Sampling, chunk: int, forbidden: Sequence | None = None) -> list:
        shards = _split(messages, self.world_size)
        banned = _split(forbidden, self.world_size) if forbidden is not None else [None] * self.world_size
        parts = self._answers(
            [a.generate_timed.remote(s, sampling, chunk, f) for a, s, f in zip(self.actors, shards, banned)], "rollout"
        )
        self.last_times["worker_generate_s"] = max(seconds for _, seconds in parts)
        return [r for part, _ in parts for r in part]

    def _teacher(self, call: str):
        if self.teacher is None:
            raise RuntimeError(f"{call} called without a teacher (algorithm=grpo)")
        return self.teacher

    def teacher_topk(
        self, teacher_messages, responses, answer_masks, micro_batch_size: int, privileged: bool = True
    ) -> list:
        ((out, seconds),) = self._answers(
            [
                self._teacher("teacher_topk").topk_timed.remote(
                    teacher_messages, responses, answer_masks, micro_batch_size, privileged
                )
            ],
            "teacher",
            ["teacher"],
        )
        self.last_times["worker_teacher_s"] = seconds
        return out

    def teacher_answer_nll(self, messages, targets, answer_masks, micro_batch_size: int, privileged: bool) -> list:
        return self._answers(
            [
                self._teacher("teacher_answer_nll").answer_nll.remote(
                    messages, targets, answer_masks, micro_batch_size, privileged
                )
            ],
            "teacher answer NLL",
            ["teacher"],
        )[0]

    def teacher_generate(self, teacher_messages: Sequence, sampling: Sampling, privileged: bool = True) -> list:
        return self._answers(
            [self._teacher("teacher_generate").generate.remote(teacher_messages, sampling, privileged)],
            "teacher probe",
            ["teacher"],
        )[0]

    def update(self, items: Sequence[dict], totals: dict, micro_batch_size: int) -> dict:
        shards = _split(items, self.world_size)
        results = self._answers(
            [a.update.remote(s, totals, micro_batch_size) for a, s in zip(self.actors, shards)], "update"
        )
        merged = merge_rank_metrics(results)
        merged.update(self.last_times)
        self.last_times = {}
        return merged

    def save(self, root: str, step: int, extra: dict, keep: int) -> str:
        return self._answers(
            [a.save.remote(root, step, extra, keep, self.writer) for a in self.actors], "checkpoint save"
        )[0]

    def load(self, path: str) -> dict:
        return self._answers([a.load.remote(path) for a in self.actors], "checkpoint load")[0]

    def save_merged(self, out_dir: str, card: str | None = None) -> str:
        """The merged HF directory, with ``card`` as its README.md (engine/models/model_card.py)."""
        return self._answers([a.save_merged.remote(out_dir, card) for a in self.actors], "merged model save")[0]

    def _answers(self, refs: list, stage: str, names: Sequence[str] | None = None) -> list:
        """``ray.get(refs)``, waiting at most ``trainer.worker_timeout_s``: a worker that does not
        answer in time (stopped, hung) fails the job with :class:`WorkerTimeoutError` naming it and
        the stage. A worker that dies fails at once (Ray raises ``RayActorError``)."""
        import time

        import ray

        names = list(names or [f"actor rank {rank}" for rank in range(len(refs))])
        deadline, late = time.monotonic() + self.timeout_s, list(refs)
        while late:
            ready, late = ray.wait(late, num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            ray.get(ready)  # a failed or dead worker raises here, at once, not at the deadline
        if late:
            who = ", ".join(names[refs.index(ref)] for ref in late)
            raise WorkerTimeoutError(
                f"{stage}: {who} did not answer within trainer.worker_timeout_s="
                f"{self.timeout_s:g} s (stopped, hung, or slower than the limit allows); "
                "the job stops; the same command resumes from the last checkpoint"
            )
        return ray.get(refs)

    def shutdown(self) -> None:
        """Stop the workers and, if this job started it, Ray; a Ctrl-C or SIGTERM meanwhile waits."""
        import ray
        from ray.util.placement_group import remove_placement_group

        from ...signals import deferred_stop

        with deferred_stop():
            if self.backend == "vllm":  # the engine's own shutdown, before its process goes
                try:
                    ray.get([a.close.remote() for a in self.actors], timeout=60)
                except Exception:  # a dead or stuck rank: ray.kill below ends it all the same
                    pass
            for handle in self.actors + ([self.teacher] if self.teacher else []):
                ray.kill(handle)
            if self.placement is not None:
                remove_placement_group(self.placement)
            shutil.rmtree(os.path.dirname(self.rendezvous), ignore_errors=True)
            if self.owns_ray:
                shutdown_ray()
