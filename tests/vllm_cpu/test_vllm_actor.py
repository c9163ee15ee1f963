"""The actor with ``rollout.backend=vllm`` on the real engine: a rollout, one optimizer step, and
the next rollout samples the stepped weights (vLLM's greedy tokens equal the HF path's on them)."""

from __future__ import annotations

import gc

import pytest
import torch
from engine_utils import build_messages, small_cfg, target

from recipe.fire_vla.engine.sampling.sequences import Sampling, generate
from recipe.fire_vla.engine.training.sft import target_ids
from recipe.fire_vla.engine.workers.actor import ActorWorker
from recipe.fire_vla.engine.workers.dist import rendezvous_file
from recipe.fire_vla.engine.workers.roles import ActorRole

GREEDY = Sampling(temperature=0.0, max_new_tokens=16, seed=0)


@pytest.fixture
def actor(tiny, tmp_path):
    # a large step, so that one update moves the greedy tokens
    cfg = small_cfg(tmp_path, ["trainer.device=cpu", "rollout.backend=vllm", "optim.lr=0.05", "optim.warmup_ratio=0"])
    worker = ActorWorker(ActorRole.of(cfg), 0, 1, rendezvous_file(), tiny[1], total_steps=2)
    yield worker
    worker.close()  # the engine's shutdown and the process group, so later engines start clean


def hf_greedy(actor, messages):
    return [r.token_ids for r in generate(actor.model, actor.processor, messages, GREEDY)]


def vllm_greedy(actor, messages):
    return [r.token_ids for r in actor.generate(messages, GREEDY, chunk=len(messages))]


def test_rollouts_after_an_optimizer_step_sample_the_new_weights(actor, tiny):
    samples = tiny[0]
    messages = [build_messages(s) for s in samples]
    assert actor.vllm is None  # built at the first rollout
    rng, frozen = torch.random.get_rng_state(), gc.get_freeze_count()
    before = vllm_greedy(actor, messages)
    # building the engine left the process as it was: global RNG and the GC heap
    assert torch.equal(torch.random.get_rng_state(), rng) and gc.get_freeze_count() == frozen
    assert before == hf_greedy(actor, messages)
    ids = target_ids(actor.processor.tokenizer, target(samples[0]))
    item = {
        "messages": messages[0],
        "response_ids": ids,
        "advantage": 1.0,
        "answer_mask": torch.zeros(len(ids), dtype=torch.bool),
        "routed": False,
        "group_id": 0,
        "teacher_ids": None,
        "teacher_logprobs": None,
    }
    actor.update([item], {"response_tokens": len(ids), "psd_tokens": 0}, micro_batch_size=1)
    assert actor.vllm_stale
    stepped = hf_greedy(actor, messages)
    assert stepped != before  # a skipped push would give `before` below
    assert vllm_greedy(actor, messages) == stepped
    assert not actor.vllm_stale and actor.vllm.asleep is False  # CPU: no sleep mode, the engine stayed up
