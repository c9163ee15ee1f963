"""One FIRE-VLA training step through verl 0.9.1's own data flow, on CPU (docs/verl.md, Tests).

Real: Ray (local) and TransferQueue started here; verl's RLHFDataset on the converter's parquet;
FireTrainer (``fire_sync``) with verl's synchronous step (``_add_batch_to_generate``, the
replay buffer, ``_balance_batch``, ``_compute_old_log_prob``, ``_compute_advantage`` with
``fire_grpo``, ``_update_actor``); FireAgentLoopWorker running verl's agent loop (single-turn
loop, reward loop worker with ``compute_score``, teacher call, TransferQueue put); verl's
ActorRolloutRefWorker with its FSDP2 engine, fetching the batch through verl's ``tqbridge`` field
selection and calling FireActorLoss on its micro-batches. Not real, because they cannot start on
CPU (tests/verl_cpu.py): vLLM (the tiny HF model answers the rollout and teacher calls) and
Ray worker groups (one rank in this process).
"""

from __future__ import annotations

import asyncio
import socket
import threading
from pathlib import Path

import pytest
import torch

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")
pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")

import ray  # noqa: E402
import transfer_queue as tq  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from fire_plugin.privileged import PrivilegedLeakError  # noqa: E402
from fire_plugin.trajectory import format_answer  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
RESPONSE_TOKENS = 96
STEPS, LR = 150, 4e-3
MEMORISED = format_answer([[1.0, 0.0]] * 6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dataset(tmp: Path):
    """Synthetic records -> the converter's rows, without the image (verl's vision path imports
    qwen_vl_utils, which needs torchvision: not installed here), as train/val parquet."""
    from recipe.fire_vla.data import synthetic, to_verl
    from recipe.fire_vla.data.prompts import prompt_text
    from recipe.fire_vla.data.records import load_records
    from recipe.fire_vla.data.splits import SplitManifest, round_prompts

    data = tmp / "data"
    synthetic.main(["--out", str(data), "--scenes", "6", "--samples-per-scene", "4", "--eval-scenes", "1",
                    "--calib-scenes", "1", "--calib-samples", "2", "--rl-prompts", "2", "--num-rounds", "1"])
    records = {s.sample_id: s for s in load_records(str(data / "records.jsonl"))}
    manifest = SplitManifest.load(str(data / "splits.json"))
    samples = {"train": [records[i] for i in round_prompts(manifest, 1, 1)],
               "val": [records[i] for i in manifest.samples("evaluation")][:2]}
    for split, rows in samples.items():
        text_rows = []
        for index, sample in enumerate(rows):
            row = to_verl.verl_row(sample, index, split)
            row["prompt"][0]["content"] = prompt_text(sample)
            del row["images"]
            text_rows.append(row)
        to_verl.write_parquet(text_rows, tmp / f"{split}.parquet")
    return [prompt_text(s) for s in samples["train"]]


def _memorising_model(path: Path, prompts: list[str]):
    """A tiny text-only Qwen2 with the project's tokenizer, then a few optimiser steps on one answer
    so that its samples parse (an untrained model never writes <answer>, and a step without routed
    answer tokens has no PSD term). Text-only because verl's Qwen2.5-VL forward breaks on
    text-only batches with transformers 5 (docs/verl.md, Limits), and images need torchvision."""
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from recipe.fire_vla.engine.tiny_model import build_tokenizer

    tok = build_tokenizer(prompts + [MEMORISED] * 4, vocab_size=400)
    torch.manual_seed(0)
    model = Qwen2ForCausalLM(Qwen2Config(
        vocab_size=len(tok), hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=2048, tie_word_embeddings=False,
        bos_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id))
    prompt_ids = [tok.apply_chat_template([{"role": "user", "content": p}], add_generation_prompt=True,
                                          tokenize=True, return_dict=False) for p in prompts]
    target = tok.encode(MEMORISED + "<|im_end|>", add_special_tokens=False)
    rows = [torch.tensor(list(ids) + target) for ids in prompt_ids]
    ids = torch.nn.utils.rnn.pad_sequence(rows, batch_first=True, padding_value=tok.pad_token_id)
    labels = torch.full_like(ids, -100)
    attention = torch.zeros_like(ids)
    for i, row in enumerate(rows):
        labels[i, len(row) - len(target):len(row)] = row[-len(target):]
        attention[i, :len(row)] = 1
    optimiser = torch.optim.Adam(model.parameters(), lr=LR)
    for _ in range(STEPS):
        loss = model(input_ids=ids, attention_mask=attention, labels=labels).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    model.save_pretrained(path, safe_serialization=True)
    tok.save_pretrained(path)
    return model.eval(), tok


def _config(tmp: Path, model_path: Path):
    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose("fire_vla", overrides=[
            f"data.train_files={tmp / 'train.parquet'}", f"data.val_files={tmp / 'val.parquet'}",
            "data.train_batch_size=2", "data.max_prompt_length=1024", f"data.max_response_length={RESPONSE_TOKENS}",
            "data.filter_overlong_prompts=false", "data.dataloader_num_workers=0",
            f"actor_rollout_ref.model.path={model_path}",
            # no flash-attn on CPU, and sdpa cannot keep packed sequences apart: padded micro-batches
            "++actor_rollout_ref.model.override_config.attn_implementation=sdpa",
            "actor_rollout_ref.model.use_remove_padding=false",
            "actor_rollout_ref.actor.ppo_mini_batch_size=2", "actor_rollout_ref.actor.ppo_micro_batch_size_per_gpu=2",
            "actor_rollout_ref.rollout.log_prob_micro_batch_size_per_gpu=2", "actor_rollout_ref.rollout.n=2",
            "actor_rollout_ref.rollout.prompt_length=1024", f"actor_rollout_ref.rollout.response_length={RESPONSE_TOKENS}",
            "actor_rollout_ref.actor.optim.lr=1e-4",
            # two groups: at the paper's 0.3 whether one routes depends on the samples; at 1 every
            # group with >= half valid answers routes, so the step has PSD tokens to check
            "algorithm.fire.route_quantile=1.0",
            "distillation.teacher_models.teacher_model.inference.prompt_length=1152",
            "trainer.n_gpus_per_node=1", "distillation.n_gpus_per_node=1",
            f"trainer.default_local_dir={tmp / 'ckpt'}", "trainer.logger=[console]",
            "transfer_queue.backend.SimpleStorage.num_data_storage_units=1"])   # one storage actor
    OmegaConf.resolve(cfg)
    return cfg


class _LoopThread:
    """An event loop in a thread: verl's agent-loop worker spawns its rollouts as background tasks."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout=120)

    def construct(self, cls, *args):
        """``cls(*args)`` inside the loop (verl's reward worker keeps the loop it was made in)."""
        async def make():
            return cls(*args)
        return self.run(make())

    def stop(self):
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)


class _AgentLoopManager:
    """verl's AgentLoopManagerTQ with one in-process worker (``generate_sequences`` as verl calls it)."""

    def __init__(self, worker, loop: _LoopThread):
        self.worker, self.loop = worker, loop

    def generate_sequences(self, prompts):
        self.loop.run(self.worker.generate_sequences(prompts))


@pytest.fixture(scope="module")
def verl_step(tmp_path_factory):
    """A FireTrainer wired as verl's TaskRunner wires it, on CPU (module doc)."""
    from verl.experimental.reward_loop.reward_loop import RewardLoopWorker
    from verl.utils.config import omega_conf_to_dataclass
    from verl.workers.engine_workers import ActorRolloutRefWorker

    from recipe.fire_vla.engine.model import generation_eos_ids
    from recipe.fire_vla.hosts.verl import FireAgentLoopWorker, FireTrainer

    from verl_cpu import (HFServer, InProcessHandle, InProcessWorkerGroup, NoWeightSync,
                           use_cpu_platform)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # tiny tensors: a second OpenMP thread only waits on a busy machine
    tmp = tmp_path_factory.mktemp("verl_flow")
    prompts = _dataset(tmp)
    model, tok = _memorising_model(tmp / "model", prompts)
    cfg = _config(tmp, tmp / "model")

    use_cpu_platform()
    port = _free_port()
    with pytest.MonkeyPatch.context() as env:
        # verl's Worker reads its rank from the environment, as a Ray worker group sets it
        for key, value in {"WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1",
                           "MASTER_PORT": str(port)}.items():
            env.setenv(key, value)
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group("gloo", rank=0, world_size=1, init_method=f"tcp://127.0.0.1:{port}")
        # two logical GPUs: the pools' count (trainer 1 + teacher 1) is what FireTrainer checks
        ray.init(num_cpus=4, num_gpus=2, include_dashboard=False)
        tq.init(cfg.transfer_queue)
        loop = _LoopThread()
        try:
            trainer = FireTrainer(cfg)
            trainer.replay_buffer.poll_interval = 0.1
            trainer._init_tokenizer()
            trainer._init_dataloader()
            actor = ActorRolloutRefWorker(config=cfg.actor_rollout_ref, role="actor", distillation_config=cfg.distillation)
            actor.init_model()
            trainer.actor_rollout_wg = InProcessWorkerGroup(actor)
            trainer.checkpoint_manager = NoWeightSync()
            trainer.distillation_config = omega_conf_to_dataclass(cfg.distillation)
            trainer.global_steps, trainer.curr_step_profile = 1, False
            trainer.on_init_end()

            server = HFServer(model, RESPONSE_TOKENS, generation_eos_ids(tok))
            reward = loop.construct(RewardLoopWorker, cfg)
            trainer.reward_loop_manager = type("Rewards", (), {"reward_loop_worker_handles": [reward]})()
            worker = FireAgentLoopWorker(cfg, llm_client=server, teacher_client={"default": server},
                                         reward_loop_worker_handles=[InProcessHandle(reward)])
            trainer.agent_loop_manager = _AgentLoopManager(worker, loop)
            yield trainer
        finally:
            loop.stop()
            tq.close()
            ray.shutdown()
            torch.distributed.destroy_process_group()
            torch.set_num_threads(threads)


def test_one_fire_step_through_verls_data_flow(verl_step):
    from recipe.fire_vla.hosts.verl import FireReplayBuffer

    trainer = verl_step
    # fire_sync is verl's synchronous trainer: sync buffer, whole-batch dataloader fetches
    assert trainer.trainer_mode == "sync" and type(trainer.replay_buffer) is FireReplayBuffer
    assert trainer.train_dataloader.batch_size == trainer.config.data.train_batch_size == 2
    metrics, timing = {}, {}
    batch = trainer.step(metrics, timing)
    assert len(batch) == 4                                         # 2 prompts x rollout.n 2
    assert metrics["fire/psd_tokens"] > 0                          # ... some answer tokens are routed ...
    assert metrics["actor/fire_psd_tokens"] == metrics["fire/psd_tokens"]   # ... and the loss saw them all
    assert metrics["actor/fire_psd_loss"] > 0
    tq.kv_clear(keys=batch.keys, partition_id=batch.partition_id)


def test_a_leak_in_the_teacher_input_stops_the_step(verl_step, tmp_path):
    """A prompt with <priv> fails in the agent-loop worker; verl would mark the group failed and
    go on. The step raises the leak instead, without drawing new prompts."""
    from recipe.fire_vla.data import to_verl

    trainer = verl_step
    rows = [{"data_source": "fire_vla", "prompt": [{"role": "user", "content": f"Drive. <priv>(1.00, 0.00)</priv> {i}"}],
             "reward_model": {"style": "rule", "ground_truth": "[[1, 0], [2, 0], [3, 0], [4, 0], [5, 0], [6, 0]]"},
             "extra_info": {"index": i}} for i in range(2)]
    to_verl.write_parquet(rows, tmp_path / "leak.parquet")
    train_files = trainer.config.data.train_files
    trainer.config.data.train_files = str(tmp_path / "leak.parquet")
    trainer._init_dataloader()
    refills = []
    trainer.replay_buffer.refill_fn = refills.append
    try:
        with pytest.raises(PrivilegedLeakError, match=r"privileged teacher input failed for 2 prompt group.*<priv>"):
            trainer.step({}, {})
        assert refills == []
    finally:
        listed = (tq.kv_list("train") or {}).get("train", {})
        if listed:
            tq.kv_clear(keys=list(listed), partition_id="train")
        trainer.config.data.train_files = train_files   # the next test draws the real prompts again
        trainer._init_dataloader()
        trainer.replay_buffer.refill_fn = trainer._add_prompts_to_generate


def test_a_rollout_error_stops_the_step_with_the_original_error(verl_step):
    """One aborted generate request (as a vLLM server error would be) leaves its group short of
    a response; verl would mark the group failed and train without it. The step raises the
    original error instead."""
    trainer = verl_step
    server = trainer.agent_loop_manager.worker.llm_client   # the CPU stand-in of verl's vLLM server
    calls = []
    original = server.generate

    async def aborted_once(request_id, **kwargs):
        calls.append(request_id)
        if len(calls) == 1:
            raise ConnectionResetError("vLLM server aborted the request")
        return await original(request_id, **kwargs)

    server.generate = aborted_once
    try:
        with pytest.raises(RuntimeError, match=r"rollout failed for 1 prompt group.*ConnectionResetError: "
                                               r"vLLM server aborted the request"):
            trainer.step({}, {})
    finally:
        server.generate = original
        listed = (tq.kv_list("train") or {}).get("train", {})
        if listed:
            tq.kv_clear(keys=list(listed), partition_id="train")
