"""One FIRE-VLA training step of the vision-language model through verl 0.9.1's own data flow, on
CPU (docs/verl.md, Tests).

Real: the project's tiny Qwen2.5-VL (a standard model dir: verl's ``hf_processor`` loads a
``Qwen2_5_VLProcessor`` from it); ``python -m recipe.fire_vla.data.to_verl``'s parquet with its
embedded images, read by verl's RLHFDataset (vision path, overlong filter on); Ray (local) and
TransferQueue started here; FireTrainer (``fire_sync``) with verl's synchronous step
(``_add_batch_to_generate``, the replay buffer, ``_balance_batch``, ``_compute_old_log_prob``,
``_compute_advantage`` with ``fire_grpo``, ``_update_actor``); FireAgentLoopWorker running verl's
agent loop (single-turn loop with its image, reward loop worker with ``compute_score``, the
privileged teacher call with the image, ``multi_modal_inputs`` and mrope position ids, the
TransferQueue put); verl's ActorRolloutRefWorker with its FSDP2 engine, fetching the batch through
verl's ``tqbridge`` field selection and calling FireActorLoss on its micro-batches. Not real,
because they cannot start on CPU (tests/verl_cpu.py): verl's vLLM servers (the tiny HF model
answers the rollout and teacher calls) and Ray worker groups (one rank in this process).
"""

from __future__ import annotations

import asyncio
import socket
import sys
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

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))  # gpu_check_verl_prep: the GPU check's model, made here on CPU
RESPONSE_TOKENS = 96
STEPS, LR = 120, 4e-3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dataset(tmp: Path) -> list:
    """Synthetic records with their images -> ``python -m recipe.fire_vla.data.to_verl``'s parquet."""
    from recipe.fire_vla.data import synthetic, to_verl
    from recipe.fire_vla.data.records import load_records
    from recipe.fire_vla.data.splits import SplitManifest, round_prompts

    data = tmp / "data"
    synthetic.main(
        [
            f"data.root={data}",
            "data.num_scenes=6",
            "data.samples_per_scene=4",
            "data.eval_scenes=1",
            "data.calib_scenes=1",
            "data.calib_samples=2",
            "data.rl_prompts=2",
            "rounds=1",
            "trainer.seed=0",
        ]
    )
    to_verl.convert(data, tmp, round_index=1, val_samples=2)
    records = {s.sample_id: s for s in load_records(str(data / "records.jsonl"))}
    return [records[i] for i in round_prompts(SplitManifest.load(str(data / "splits.json")), 1, 1)]


def _memorising_model(path: Path, train: list):
    """The project's tiny Qwen2.5-VL (its own factory, a standard model dir), after the GPU check's
    memorising steps (bench/gpu_check_verl_prep.py) on one answer after each training prompt with
    its image: an untrained model never writes <answer>, and without parsed answers no group is
    routed and the step has no PSD term."""
    from gpu_check_verl_prep import ANSWER, PIXELS, memorise

    from recipe.fire_vla.data.prompts import text_corpus
    from recipe.fire_vla.engine.models.tiny_model import build_tiny_model

    _, model, processor = build_tiny_model(
        path, list(text_corpus(train)) + [ANSWER] * 4, vocab_size=400, return_objects=True, **PIXELS
    )
    loss = memorise(model, processor, train, STEPS, "cpu", lr=LR)
    assert loss < 0.05, f"the tiny model did not learn the answer (loss {loss:.3f})"
    model.save_pretrained(path, safe_serialization=True)
    return model.eval(), processor


def _config(tmp: Path, model_path: Path):
    with initialize_config_dir(config_dir=str(ROOT / "conf/verl"), version_base=None):
        cfg = compose(
            "fire_vla",
            overrides=[
                f"data.train_files={tmp / 'train.parquet'}",
                f"data.val_files={tmp / 'val.parquet'}",
                "data.train_batch_size=2",
                "data.max_prompt_length=1024",
                f"data.max_response_length={RESPONSE_TOKENS}",
                "data.dataloader_num_workers=0",
                f"actor_rollout_ref.model.path={model_path}",
                "actor_rollout_ref.actor.ppo_mini_batch_size=2",
                "actor_rollout_ref.actor.ppo_micro_batch_size_per_gpu=2",
                "actor_rollout_ref.rollout.log_prob_micro_batch_size_per_gpu=2",
                "actor_rollout_ref.rollout.n=2",
                "actor_rollout_ref.rollout.prompt_length=1024",
                f"actor_rollout_ref.rollout.response_length={RESPONSE_TOKENS}",
                "actor_rollout_ref.actor.optim.lr=1e-4",
                # two groups: at the paper's 0.3 whether one routes depends on the samples; at 1 every
                # group with >= half valid answers routes, so the step has PSD tokens to check
                "algorithm.fire.route_quantile=1.0",
                "distillation.teacher_models.teacher_model.inference.prompt_length=1152",
                "trainer.n_gpus_per_node=1",
                "distillation.n_gpus_per_node=1",
                f"trainer.default_local_dir={tmp / 'ckpt'}",
                "trainer.logger=[console]",
                "transfer_queue.backend.SimpleStorage.num_data_storage_units=1",
            ],
        )  # one storage actor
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
    from verl_cpu import HFServer, InProcessHandle, InProcessWorkerGroup, NoWeightSync, use_cpu_platform

    from recipe.fire_vla.engine.models.model import generation_eos_ids
    from recipe.fire_vla.hosts.verl import FireAgentLoopWorker, FireTrainer

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second OpenMP thread only waits on a busy machine
    tmp = tmp_path_factory.mktemp("verl_flow")
    train = _dataset(tmp)
    model, processor = _memorising_model(tmp / "model", train)
    cfg = _config(tmp, tmp / "model")

    use_cpu_platform()
    port = _free_port()
    with pytest.MonkeyPatch.context() as env:
        # verl's Worker reads its rank from the environment, as a Ray worker group sets it
        for key, value in {
            "WORLD_SIZE": "1",
            "RANK": "0",
            "LOCAL_RANK": "0",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }.items():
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
            actor = ActorRolloutRefWorker(
                config=cfg.actor_rollout_ref, role="actor", distillation_config=cfg.distillation
            )
            actor.init_model()
            actor_inputs = []  # what verl's FSDP engine hands the model, per micro-batch forward
            actor.actor.engine.module.register_forward_pre_hook(
                lambda module, args, kwargs: actor_inputs.append(
                    {k: v for k, v in kwargs.items() if isinstance(v, torch.Tensor)}
                ),
                with_kwargs=True,
            )
            trainer.actor_rollout_wg = InProcessWorkerGroup(actor)
            trainer.checkpoint_manager = NoWeightSync()
            trainer.distillation_config = omega_conf_to_dataclass(cfg.distillation)
            trainer.global_steps, trainer.curr_step_profile = 1, False
            trainer.on_init_end()

            server = HFServer(
                model,
                RESPONSE_TOKENS,
                generation_eos_ids(processor.tokenizer),
                image_processor=processor.image_processor,
            )
            reward = loop.construct(RewardLoopWorker, cfg)
            trainer.reward_loop_manager = type("Rewards", (), {"reward_loop_worker_handles": [reward]})()
            worker = FireAgentLoopWorker(
                cfg,
                llm_client=server,
                teacher_client={"default": server},
                reward_loop_worker_handles=[InProcessHandle(reward)],
            )
            trainer.agent_loop_manager = _AgentLoopManager(worker, loop)
            trainer.actor_inputs = actor_inputs
            yield trainer
        finally:
            loop.stop()
            tq.close()
            ray.shutdown()
            torch.distributed.destroy_process_group()
            torch.set_num_threads(threads)


def test_one_fire_step_through_verls_data_flow(verl_step):
    from transformers import Qwen2_5_VLProcessor

    from recipe.fire_vla.hosts.verl import FireReplayBuffer

    trainer = verl_step
    # verl loaded the processor from the project's model dir as a vision-language one
    assert type(trainer.processor) is Qwen2_5_VLProcessor
    # fire_sync is verl's synchronous trainer: sync buffer, whole-batch dataloader fetches
    assert trainer.trainer_mode == "sync" and type(trainer.replay_buffer) is FireReplayBuffer
    assert trainer.train_dataloader.batch_size == trainer.config.data.train_batch_size == 2
    server = trainer.agent_loop_manager.worker.llm_client
    server.requests.clear()
    trainer.actor_inputs.clear()
    metrics, timing = {}, {}
    batch = trainer.step(metrics, timing)
    assert len(batch) == 4  # 2 prompts x rollout.n 2
    assert metrics["fire/psd_tokens"] > 0  # ... some answer tokens are routed ...
    assert metrics["actor/fire_psd_tokens"] == metrics["fire/psd_tokens"]  # ... and the loss saw them all
    assert metrics["actor/fire_psd_loss"] > 0

    # the rollouts and the teacher saw the image: the same expanded image tokens, the same one image
    image_pad = trainer.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    rollouts = [r for r in server.requests if r["kind"] == "rollout"]
    teacher = [r for r in server.requests if r["kind"] == "teacher"]
    assert len(rollouts) == len(teacher) == 4
    for request in rollouts + teacher:
        assert request["images"] == 1 and request["prompt_ids"].count(image_pad) > 0
    assert {r["prompt_ids"].count(image_pad) for r in teacher} == {rollouts[0]["prompt_ids"].count(image_pad)}
    # teacher rows: one per token of c^T + response (verl asserts it; checked here on what came back)
    assert all(r["rows"] == len(r["prompt_ids"]) for r in teacher)
    priv = trainer.processor.tokenizer.encode("<priv>", add_special_tokens=False)
    assert all(_contains(r["prompt_ids"], priv) for r in teacher)
    assert not any(_contains(r["prompt_ids"], priv) for r in rollouts)

    # the actor's model got the image features and mrope position ids (text row + 3 rope rows)
    assert trainer.actor_inputs, "the actor never ran its model"
    for inputs in trainer.actor_inputs:
        rows, positions = inputs["input_ids"].shape, inputs["position_ids"]
        assert {"pixel_values", "image_grid_thw"} <= inputs.keys()
        assert positions.shape in ((rows[0], 4, rows[1]), (4, rows[0], rows[1])), positions.shape
        assert int((inputs["input_ids"] == image_pad).sum()) == int(inputs["image_grid_thw"].prod(-1).sum()) // 4
    tq.kv_clear(keys=batch.keys, partition_id=batch.partition_id)


def _contains(ids: list[int], part: list[int]) -> bool:
    return any(ids[i : i + len(part)] == part for i in range(len(ids) - len(part) + 1))


def test_a_leak_in_the_teacher_input_stops_the_step(verl_step, tmp_path):
    """A prompt with <priv> fails in the agent-loop worker; verl would mark the group failed and
    go on. The step raises the leak instead, without drawing new prompts."""
    import pyarrow.parquet as pq

    from recipe.fire_vla.data import to_verl

    trainer = verl_step
    rows = pq.read_table(trainer.config.data.train_files).to_pylist()
    for row in rows:  # the converter's rows (image and all), the hint leaked into the text
        row["prompt"][0]["content"] += " <priv>(1.00, 0.00)</priv>"
    to_verl.write_parquet(rows, tmp_path / "leak.parquet")
    train_files = trainer.config.data.train_files
    trainer.config.data.train_files = str(tmp_path / "leak.parquet")
    trainer._init_dataloader()
    refills = []
    trainer.replay_buffer.refill_fn = refills.append
    try:
        # the step stops at the first sync that sees a failed group: one or both of the two, by timing
        with pytest.raises(PrivilegedLeakError, match=r"privileged teacher input failed for [12] prompt group.*<priv>"):
            trainer.step({}, {})
        assert refills == []
    finally:
        listed = (tq.kv_list("train") or {}).get("train", {})
        if listed:
            tq.kv_clear(keys=list(listed), partition_id="train")
        trainer.config.data.train_files = train_files  # the next test draws the real prompts again
        trainer._init_dataloader()
        trainer.replay_buffer.refill_fn = trainer._add_prompts_to_generate


def test_a_rollout_error_stops_the_step_with_the_original_error(verl_step):
    """One aborted generate request (as a vLLM server error would be) leaves its group short of
    a response; verl would mark the group failed and train without it. The step raises the
    original error instead."""
    trainer = verl_step
    server = trainer.agent_loop_manager.worker.llm_client  # the CPU stand-in of verl's vLLM server
    calls = []
    original = server.generate

    async def aborted_once(request_id, **kwargs):
        calls.append(request_id)
        if len(calls) == 1:
            raise ConnectionResetError("vLLM server aborted the request")
        return await original(request_id, **kwargs)

    server.generate = aborted_once
    try:
        with pytest.raises(
            RuntimeError,
            match=r"rollout failed for 1 prompt group.*ConnectionResetError: "
            r"vLLM server aborted the request "
            r"\(raised at .*test_verl_flow.py:\d+, in aborted_once\)",
        ):
            trainer.step({}, {})
    finally:
        server.generate = original
        listed = (tq.kv_list("train") or {}).get("train", {})
        if listed:
            tq.kv_clear(keys=list(listed), partition_id="train")
