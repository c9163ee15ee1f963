"""What each Ray role reads of the job config: its own section, as verl hands each role its part of
``actor_rollout_ref``. The worker group builds them once from the ``JobConfig``; they are the one
place that says which settings reach a worker process (the rest of the config never leaves the driver)."""

from __future__ import annotations

from dataclasses import dataclass

from ...config import AlgorithmConfig, JobConfig, ModelConfig, OptimConfig, RolloutConfig


@dataclass(frozen=True)
class ActorRole:
    """An actor rank: the trainable policy (FSDP2) and its rollout."""

    model: ModelConfig  # its processor's pixel limits
    optim: OptimConfig
    algorithm: AlgorithmConfig  # the loss: clip ratio, loss terms and their FIRE knobs, top-k
    rollout: RolloutConfig  # sampling, the backend and vLLM's settings
    max_prompt_tokens: int  # with rollout.max_response_tokens: vLLM's max_model_len
    device: str
    seed: int  # vLLM's sampler seed
    gradient_checkpointing: bool

    @classmethod
    def of(cls, cfg: JobConfig) -> ActorRole:
        t = cfg.trainer
        return cls(
            cfg.model,
            cfg.optim,
            cfg.algorithm,
            cfg.rollout,
            cfg.data.max_prompt_tokens,
            t.device,
            t.seed,
            t.gradient_checkpointing,
        )


@dataclass(frozen=True)
class TeacherRole:
    """The frozen teacher: the round-start weights under the privileged context."""

    model: ModelConfig  # its processor's pixel limits
    top_k: int  # the top-k it ships per answer token (algorithm.top_k)
    device: str

    @classmethod
    def of(cls, cfg: JobConfig) -> TeacherRole:
        return cls(cfg.model, cfg.algorithm.top_k, cfg.trainer.device)
