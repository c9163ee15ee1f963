"""The recipe engine: actor/teacher workers in-process, then the Ray-orchestrated loop."""

from __future__ import annotations

import json

import pytest
import torch
from engine_utils import build_messages, build_teacher_messages, build_tiny, fake_samples, fake_task, small_cfg, target

from fire_plugin.hooks import ADVANTAGES, GRPOAdvantage
from recipe.fire_vla.engine.checkpoints import resume, weights
from recipe.fire_vla.engine.checkpoints.checkpoint import full_model_state_dict
from recipe.fire_vla.engine.sampling.sequences import Response
from recipe.fire_vla.engine.training.schedule import num_updates
from recipe.fire_vla.engine.training.sft import sft_batches, target_ids
from recipe.fire_vla.engine.training.trainer import Job, MetricsLog, Trainer, update_order
from recipe.fire_vla.engine.workers.actor import ActorWorker, lr_lambda
from recipe.fire_vla.engine.workers.dist import rendezvous_file
from recipe.fire_vla.engine.workers.group import WorkerGroup
from recipe.fire_vla.engine.workers.roles import ActorRole, TeacherRole
from recipe.fire_vla.engine.workers.teacher import TeacherWorker


class RouteAll(GRPOAdvantage):
    """Test-only advantage stage that routes every group, so the PSD path always runs."""

    def __call__(self, rewards, valid, seed=None):
        out = super().__call__(rewards, valid, seed)
        out.routed[:] = True
        return out


ADVANTAGES.register("route_all_test", RouteAll)


class KilledAtUpdate2(Trainer):
    """A trainer whose job is killed as update 2 starts (after updates 0 and 1 are logged)."""

    def step(self, workers, step):
        if step == 2:
            raise KeyboardInterrupt("simulated kill")
        return super().step(workers, step)


def test_update_order_is_one_epoch_without_replacement():
    order = update_order(12, 4, 3, seed=42)
    assert sorted(order.ravel().tolist()) == list(range(12))
    assert (order == update_order(12, 4, 3, seed=42)).all()
    from recipe.fire_vla.config import TrainerConfig

    assert num_updates(TrainerConfig(prompts_per_update=4), 12) == 3  # 0: one epoch
    with pytest.raises(ValueError, match=r"trainer.updates=4 x trainer.prompts_per_update=4 exceeds the 12 prompts"):
        num_updates(TrainerConfig(updates=4, prompts_per_update=4), 12)
    with pytest.raises(ValueError, match=r"trainer.prompts_per_update=16 exceeds the 12 prompts of this job"):
        num_updates(TrainerConfig(prompts_per_update=16), 12)


def test_lr_schedule_warmup_then_constant():
    f = lr_lambda(total_steps=40, warmup_ratio=0.05, schedule="constant")  # ceil(2.0) = 2 warm-up steps
    assert [f(0), f(1), f(2), f(39)] == [0.5, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="schedule"):
        lr_lambda(10, 0.1, "linear")


def test_metrics_log_truncation(tmp_path):
    log = MetricsLog(tmp_path)
    for step in range(3):
        log.write(step, {"reward_mean": 0.5})
    with open(log.path, "a") as f:
        f.write('{"update": 3, "rew')  # the line a kill cut
    log.truncate_after(1)
    assert [json.loads(line)["update"] for line in log.path.read_text().splitlines()] == [0, 1]
    log.truncate_after(-1)  # a run that starts over
    assert log.path.read_text() == ""
    for step in range(3):
        log.write(step, {"reward_mean": 0.5})
    with open(log.path, "a") as f:
        f.write('{"update": 3, "rew')  # cut, though the checkpoint covers update 3
    with pytest.warns(
        RuntimeWarning,
        match=r"metrics\.jsonl: the checkpoint covers updates 0-3, but updates "
        r"\[3\] have no metrics record",
    ):
        log.truncate_after(3)
    assert [json.loads(line)["update"] for line in log.path.read_text().splitlines()] == [0, 1, 2]
    log.path.write_text('{"update": 0}\nnot json\n{"update": 1}\n')
    with pytest.raises(ValueError, match=r"metrics\.jsonl: line 2 is not a metrics record"):
        log.truncate_after(5)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    samples = fake_samples(8)
    return samples, build_tiny(tmp_path_factory.mktemp("tiny") / "model", samples)


def _items(processor, samples, teacher, routed: bool):
    """Hand-built update items: the SFT targets as 'responses' (so answer spans exist)."""
    from recipe.fire_vla.engine.models.model import response_offsets

    tok = processor.tokenizer
    items, msgs, resp, masks = [], [], [], []
    for g, s in enumerate(samples):
        ids = target_ids(tok, target(s))
        text, offsets = response_offsets(tok, ids)
        r = Response(ids, text, offsets, True)
        msgs.append(build_messages(s))
        resp.append(ids)
        masks.append(r.answer_mask)
        items.append(
            {
                "messages": msgs[-1],
                "response_ids": ids,
                "advantage": 1.0 if g % 2 else -1.0,
                "answer_mask": r.answer_mask,
                "routed": routed,
                "group_id": g,
            }
        )
    tops = teacher.topk([build_teacher_messages(m, s) for m, s in zip(msgs, samples)], resp, masks, 2)
    for it, (ids, logp) in zip(items, tops):
        assert ids.shape == (int(it["answer_mask"].sum()), 16) and logp.shape == ids.shape
        it["teacher_ids"], it["teacher_logprobs"] = ids, logp
    totals = {
        "response_tokens": sum(len(r) for r in resp),
        "psd_tokens": sum(int(m.sum()) for m in masks) if routed else 0,
    }
    return items, totals


def test_actor_update_with_psd_in_process(tiny, tmp_path):
    samples, path = tiny
    cfg = small_cfg(tmp_path, ["trainer.device=cpu"])
    actor = ActorWorker(ActorRole.of(cfg), 0, 1, rendezvous_file(), path, total_steps=3)
    teacher = TeacherWorker(TeacherRole.of(cfg), path)
    before = {k: v.clone() for k, v in full_model_state_dict(actor.model).items()}
    items, totals = _items(actor.processor, samples[:4], teacher, routed=True)
    metrics = actor.update(items, totals, micro_batch_size=2)
    assert metrics["psd_tokens"] > 0 and metrics["psd_loss"] >= 0.0
    # teacher == student at round start, but contexts differ (<priv>), so the JSD is not 0
    assert metrics["psd_loss"] > 0.0
    assert metrics["grad_norm"] > 0 and metrics["lr"] == pytest.approx(1e-3)
    after = full_model_state_dict(actor.model)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    # teacher stays frozen
    assert all(not p.requires_grad for p in teacher.model.parameters())
    # rollout with the actor's own (sharded) weights
    from recipe.fire_vla.engine.sampling.sequences import Sampling

    out = actor.generate([build_messages(s) for s in samples[:2]], Sampling(max_new_tokens=6, seed=1), chunk=2)
    assert len(out) == 2 and all(1 <= len(r.token_ids) <= 6 for r in out)
    # checkpoint round trip of the sharded training state
    ckpt = actor.save(str(tmp_path / "ckpt"), 1, {"update": 1, "totals": {}}, keep=2)
    assert resume.is_complete(ckpt)
    assert actor.load(ckpt)["update"] == 1


@pytest.fixture(autouse=True)
def _no_process_group_leaks():
    yield
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


def _job(samples, path, out_dir, teacher=True):
    return Job(
        name="fire/round1",
        out_dir=out_dir,
        task=fake_task(),
        samples=samples,
        init_path=path,
        teacher_path=path if teacher else None,
        shuffle_seed=7,
    )


def test_trainer_end_to_end_on_ray_and_resume_after_kill(tiny, tmp_path):
    samples, path = tiny
    cfg = small_cfg(tmp_path, ["algorithm.advantage=route_all_test", "trainer.updates=3", "trainer.save_every=1"])
    # uninterrupted reference run
    ref = Trainer(cfg, _job(samples, path, tmp_path / "ref")).run()
    assert ref["updates"] == 3 and ref["rollouts"] == 3 * 2 * 2
    assert ref["routed_groups"] == 6 and ref["teacher_weights_sha256"] == ref["init_weights_sha256"]
    lines = [json.loads(line) for line in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    assert [line["update"] for line in lines] == [0, 1, 2]
    for key in (
        "reward_mean",
        "valid_fraction",
        "mean_l2",
        "routed_groups",
        "routed_responses",
        "psd_loss",
        "clip_fraction",
        "grad_norm",
        "lr",
        "tokens_per_s",
    ):
        assert key in lines[0], key
    assert list((tmp_path / "ref" / "tensorboard").iterdir())
    merged = tmp_path / "ref" / "model"
    assert ref["final_weights_sha256"] == weights.dir_weights_hash(merged) != ref["init_weights_sha256"]

    with pytest.raises(KeyboardInterrupt):
        KilledAtUpdate2(cfg, _job(samples, path, tmp_path / "run")).run()
    assert resume.latest_checkpoint(tmp_path / "run" / "checkpoints").name == "step_000002"
    # a resume that would change the experiment is refused before any worker starts, naming each key
    changed = small_cfg(
        tmp_path,
        [
            "algorithm.advantage=route_all_test",
            "trainer.updates=3",
            "trainer.save_every=1",
            "optim.lr=5e-4",
            "trainer.seed=7",
        ],
    )
    with pytest.raises(
        ValueError,
        match=r"fire/round1: resuming from .*step_000002: these settings differ from the "
        r"run it would resume .*config.json\): optim.lr 0.001 -> 0.0005, "
        r"trainer.seed 42 -> 7; rerun with the run's settings",
    ):
        Trainer(changed, _job(samples, path, tmp_path / "run")).run()
    # ... one that only watches it differently goes on, and says what it changed
    cfg = small_cfg(
        tmp_path,
        [
            "algorithm.advantage=route_all_test",
            "trainer.updates=3",
            "trainer.save_every=1",
            "trainer.worker_timeout_s=900",
        ],
    )
    resumed = Trainer(cfg, _job(samples, path, tmp_path / "run")).run()
    assert json.loads((tmp_path / "run" / "resumes.json").read_text()) == [
        {
            "checkpoint": str(tmp_path / "run" / "checkpoints" / "step_000002"),
            "changed": {"trainer.worker_timeout_s": [3600.0, 900.0]},
        }
    ]
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [line["update"] for line in lines] == [0, 1, 2]
    # same seeds + restored weights, optimizer and scheduler: the resumed run ends where the reference did
    assert resumed["final_weights_sha256"] == ref["final_weights_sha256"]


def test_restart_without_checkpoint_and_an_untrusted_done_json(tiny, tmp_path, caplog):
    samples, path = tiny
    cfg = small_cfg(tmp_path, ["algorithm=grpo", "trainer.updates=3", "trainer.save_every=0"])
    out = tmp_path / "job"

    # killed before its first checkpoint: the rerun starts over, and metrics.jsonl holds one run's updates
    with pytest.raises(KeyboardInterrupt):
        KilledAtUpdate2(cfg, _job(samples, path, out, teacher=False)).run()
    assert resume.latest_checkpoint(out / "checkpoints") is None
    with caplog.at_level("WARNING", logger="recipe.fire_vla.engine.training.trainer"):
        done = Trainer(cfg, _job(samples, path, out, teacher=False)).run()
    assert "restarting from update 0" in caplog.text and str(out / "metrics.jsonl") in caplog.text
    updates = [json.loads(line)["update"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert updates == [0, 1, 2]
    # done.json is trusted only while the merged weights hash to its final_weights_sha256
    safetensors_file = out / "model" / "model.safetensors"
    safetensors_file.write_bytes(safetensors_file.read_bytes()[: safetensors_file.stat().st_size // 2])
    caplog.clear()
    with caplog.at_level("INFO"):
        again = Trainer(cfg, _job(samples, path, out, teacher=False)).run()
    assert f"not trusting {out / 'done.json'}" in caplog.text
    assert f"resuming from {out / 'checkpoints' / 'step_000003'} at update 3" in caplog.text
    # redone from the final checkpoint: the same weights as before, exported again; no update repeated
    assert again["final_weights_sha256"] == done["final_weights_sha256"] == weights.dir_weights_hash(out / "model")
    assert [json.loads(line)["update"] for line in (out / "metrics.jsonl").read_text().splitlines()] == [0, 1, 2]


class RecordingGroup(WorkerGroup):
    """The real Ray worker group, also keeping each update's responses and merged actor metrics."""

    generated: list = []
    merged: list = []

    def generate(self, *args, **kwargs):
        out = super().generate(*args, **kwargs)
        RecordingGroup.generated.append(out)
        return out

    def update(self, *args, **kwargs):
        out = super().update(*args, **kwargs)
        RecordingGroup.merged.append(out)
        return out


def test_rank_metrics_merge_into_global_values():
    from recipe.fire_vla.engine.workers.group import merge_rank_metrics

    ranks = [
        {
            "response_tokens": 30.0,
            "psd_tokens": 4.0,
            "psd_loss": 0.1,
            "clip_fraction": 0.1,
            "psd_capped_fraction": 0.5,
            "grad_norm": 2.0,
            "update_s": 1.0,
        },
        {
            "response_tokens": 10.0,
            "psd_tokens": 0.0,
            "psd_loss": 0.0,
            "clip_fraction": 0.5,
            "psd_capped_fraction": 0.0,
            "grad_norm": 2.0,
            "update_s": 3.0,
        },
    ]
    merged = merge_rank_metrics(ranks)
    assert merged["response_tokens"] == 40 and merged["psd_tokens"] == 4 and merged["psd_loss"] == 0.1
    assert merged["clip_fraction"] == pytest.approx((30 * 0.1 + 10 * 0.5) / 40)  # token-weighted
    assert merged["psd_capped_fraction"] == 0.5 and merged["grad_norm"] == 2.0 and merged["update_s"] == 3.0


def test_two_fsdp_ranks_match_the_global_normalisation(tiny, tmp_path):
    """world_size=2: FSDP2 over gloo in two Ray actors, synced generation, one optimizer step
    per update; PSD and GRPO normalisers are global, so the routed-token counts add up."""
    samples, path = tiny
    # the probe off: its round-start and round-end rollouts would sit between the updates' own
    cfg = small_cfg(
        tmp_path,
        [
            "algorithm.advantage=route_all_test",
            "trainer.updates=2",
            "trainer.world_size=2",
            "trainer.micro_batch_size=1",
            "trainer.save_every=0",
            "trainer.teacher_probe_prompts=0",
        ],
    )
    out = Trainer(cfg, _job(samples, path, tmp_path / "w2"), workers_factory=RecordingGroup).run()
    lines = [json.loads(line) for line in (tmp_path / "w2" / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 2 and out["rollouts"] == 8
    assert all(line["routed_groups"] == 2 for line in lines)
    # counts are the whole batch's at any world size: the logged line and the group's merge of the
    # two ranks' update metrics both add up every sampled token (not rank 0's half)
    for line, responses, merged in zip(lines, RecordingGroup.generated, RecordingGroup.merged):
        tokens = sum(len(r.token_ids) for r in responses)
        assert len(responses) == 4 and line["response_tokens"] == merged["response_tokens"] == tokens
        assert line["psd_tokens"] == merged["psd_tokens"]
    assert (tmp_path / "w2" / "model" / "config.json").exists()
    assert resume.latest_checkpoint(tmp_path / "w2" / "checkpoints").name == "step_000002"


def test_gradient_checkpointing_gives_the_same_loss_and_gradients(tiny, tmp_path):
    """trainer.gradient_checkpointing recomputes the decoder blocks in the backward pass and changes
    neither the loss nor any gradient (the full-sequence forward it takes against the shared-prompt one)."""
    samples, path = tiny
    teacher = TeacherWorker(TeacherRole.of(small_cfg(tmp_path / "teacher", ["trainer.device=cpu"])), path)
    results = {}
    for on in (False, True):
        cfg = small_cfg(tmp_path / str(on), ["trainer.device=cpu", f"trainer.gradient_checkpointing={str(on).lower()}"])
        actor = ActorWorker(ActorRole.of(cfg), 0, 1, rendezvous_file(), path, total_steps=3)
        items, totals = _items(actor.processor, samples[:4], teacher, routed=True)
        mlp, phase, calls = actor.model.model.language_model.layers[0].mlp, ["forward"], []
        forward = mlp.forward

        def counted(*args, calls=calls, phase=phase, forward=forward, **kwargs):  # this iteration's lists
            calls.append(phase[0])
            return forward(*args, **kwargs)

        mlp.forward = counted
        actor.model.train()
        loss, metrics = actor._micro_loss(items, totals)
        phase[0] = "backward"
        loss.backward()
        grads = {n: p.grad.clone() for n, p in actor.model.named_parameters() if p.grad is not None}
        results[on] = float(loss.detach()), metrics["psd_loss"], grads, calls.count("backward")
    (loss, psd, grads, recomputed), (loss_c, psd_c, grads_c, recomputed_c) = results[False], results[True]
    assert recomputed == 0 and recomputed_c > 0 and psd > 0
    assert loss_c == pytest.approx(loss, abs=1e-6) and psd_c == pytest.approx(psd, abs=1e-7)
    assert grads.keys() == grads_c.keys() and len(grads) > 0
    for name, grad in grads.items():
        assert torch.allclose(grads_c[name], grad, atol=1e-6, rtol=1e-5), name


def test_a_non_finite_update_stops_before_it_is_applied(tiny, tmp_path):
    """A NaN term stops the update with one line naming the update and the term; no weight moves."""
    from recipe.fire_vla.engine.checkpoints.checkpoint import NonFiniteError

    samples, path = tiny
    actor = ActorWorker(
        ActorRole.of(small_cfg(tmp_path, ["trainer.device=cpu"])), 0, 1, rendezvous_file(), path, total_steps=3
    )
    teacher = TeacherWorker(TeacherRole.of(small_cfg(tmp_path / "t", ["trainer.device=cpu"])), path)
    items, totals = _items(actor.processor, samples[:4], teacher, routed=True)
    before = {k: v.clone() for k, v in full_model_state_dict(actor.model).items()}
    items[1]["advantage"] = float("nan")
    with pytest.raises(
        NonFiniteError,
        match=r"^fire update 0: grpo_loss is nan: stopped before the step, nothing "
        r"applied or saved; the learning rate was 0.001 \(optim.lr=0.001\)$",
    ):
        actor.update(items, totals, micro_batch_size=2)
    after = full_model_state_dict(actor.model)
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_sft_batches_are_seeded_epochs_of_permutations():
    import numpy as np

    batches = sft_batches(10, 4, 7, seed=3)  # 28 draws: two epochs and 8 of a third
    assert batches.shape == (7, 4) and np.array_equal(batches, sft_batches(10, 4, 7, seed=3))
    flat = batches.reshape(-1)
    assert all(sorted(flat[lo : lo + 10]) == list(range(10)) for lo in (0, 10))
    assert len(set(flat[20:].tolist())) == 8 and not np.array_equal(batches, sft_batches(10, 4, 7, seed=4))
    # a batch larger than the samples is full, from the next epochs
    assert sft_batches(3, 8, 2, seed=0).shape == (2, 8)


def test_sft_takes_the_same_steps_with_its_prompts_encoded_once_or_per_step(tiny, tmp_path, monkeypatch):
    from recipe.fire_vla.engine.training import sft

    samples, path = tiny
    cfg = small_cfg(tmp_path, ["sft.max_steps=3", "sft.batch_size=2", "sft.eval_samples=0"])
    built = []
    real = sft.prompt_cache
    monkeypatch.setattr(sft, "prompt_cache", lambda *a: built.append(real(*a)) or built[-1])
    losses = {}
    for budget in (2**30, 0):  # 0: nothing fits, every step encodes its batch
        monkeypatch.setattr(sft, "PROMPT_CACHE_BYTES", budget)
        out = tmp_path / f"sft-{budget}"
        sft.run_sft(cfg, fake_task(), path, out, samples[:4], samples[4:])
        losses[budget] = [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(built[0]) == 4 and built[1] is None
    assert losses[0] == pytest.approx(losses[2**30], rel=1e-6) and len(losses[0]) == 3


def test_sft_stops_at_a_non_finite_loss_and_saves_nothing(tiny, tmp_path, monkeypatch):
    from recipe.fire_vla.engine.checkpoints.checkpoint import NonFiniteError
    from recipe.fire_vla.engine.training import sft

    samples, path = tiny
    cfg = small_cfg(tmp_path, ["sft.max_steps=3", "sft.batch_size=2", "sft.eval_samples=0"])
    real, calls = sft.sft_loss, []

    def nan_at_step_1(*args, **kwargs):  # as sft.lr=1e30 gives from its second step
        calls.append(1)
        loss = real(*args, **kwargs)
        return loss * float("nan") if len(calls) == 2 else loss

    monkeypatch.setattr(sft, "sft_loss", nan_at_step_1)
    with pytest.raises(NonFiniteError, match=r"^sft step 1: loss is nan: stopped before the step"):
        sft.run_sft(cfg, fake_task(), path, tmp_path / "sft", samples[:4], samples[4:])
    assert not (tmp_path / "sft" / "model").exists() and not (tmp_path / "sft" / "done.json").exists()


def test_an_update_count_the_data_cannot_fill_is_refused_before_sft(tmp_path):
    """``trainer.updates`` past one epoch: one ValueError at the entry, before the data, Ray and the SFT
    stage that an empty run dir would run first (it failed inside the trainer, after SFT)."""
    from recipe.fire_vla.__main__ import run_command

    run_dir = tmp_path / "run"
    with pytest.raises(
        ValueError,
        match=r"^trainer.updates=100 x trainer.prompts_per_update=\d+ exceeds the \d+ "
        r"prompts of this job \(one epoch without replacement\) \(data.rl_prompts\)$",
    ):
        run_command(["preset=smoke", "algorithm=grpo", f"run_dir={run_dir}", "trainer.updates=100"])
    assert not (run_dir / "data").exists() and not (run_dir / "sft").exists()
