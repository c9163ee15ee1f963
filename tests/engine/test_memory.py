"""The GPU memory plan (engine/memory.py) against hand-computed bytes, for Qwen2.5-VL-3B on 80 GiB."""

from __future__ import annotations

import pytest
import torch

from recipe.fire_vla.engine import memory
from recipe.fire_vla.engine.memory import GIB, check_job_memory, check_plan, count_parameters, rank0_plan
from recipe.fire_vla.engine.model import load_model_and_processor

from engine_utils import build_tiny, fake_samples

QWEN_3B = 3_750_000_000     # Qwen2.5-VL-3B: ~3.75e9 parameters with its vision tower
GPU = 80 * GIB


def test_plan_bytes_by_holder():
    plan = rank0_plan(QWEN_3B, world_size=1, gpu_bytes=GPU, with_teacher=True, vllm_share=0.4)
    assert plan == {"actor": 16 * QWEN_3B, "teacher": 2 * QWEN_3B, "vllm": 0.4 * GPU, "headroom": 0.1 * GPU}
    # 55.88 + 6.98 + 32 + 8 = 102.86 GiB
    assert sum(plan.values()) / GIB == pytest.approx(102.86, abs=0.01)
    four = rank0_plan(QWEN_3B, world_size=4, gpu_bytes=GPU, with_teacher=True)
    assert four["actor"] == 4 * QWEN_3B and four["vllm"] == 0.0    # 13.97 + 6.98 + 8 = 28.96 GiB


def test_3b_on_80_gib_fits_with_hf_rollouts_not_with_vllm_at_world_size_1():
    with pytest.raises(ValueError, match=r"rank 0 needs 102\.9 GiB \(actor 55\.9, teacher 7\.0, vllm 32\.0, "
                                         r"headroom 8\.0\) of its 80\.0 GiB.*rollout.gpu_memory_utilization"):
        check_plan(rank0_plan(QWEN_3B, 1, GPU, True, 0.4), GPU, "the 3B")
    check_plan(rank0_plan(QWEN_3B, 1, GPU, True), GPU, "the 3B")      # HF rollouts: 70.86 GiB
    check_plan(rank0_plan(QWEN_3B, 4, GPU, True), GPU, "the 3B")      # the paper's 4 ranks: 28.96 GiB


def test_parameters_are_counted_from_the_safetensors_headers(tmp_path):
    path = build_tiny(tmp_path / "m", fake_samples(2))
    model, _ = load_model_and_processor(path, dtype=torch.float32)
    assert count_parameters(path) == sum(t.numel() for t in model.state_dict().values())
    with pytest.raises(ValueError, match="no \\*.safetensors"):
        count_parameters(tmp_path)


def test_the_job_check_reads_the_checkpoint_and_skips_an_unknown_gpu(tmp_path, monkeypatch):
    path = build_tiny(tmp_path / "m", fake_samples(2))
    params = count_parameters(path)
    tiny_gpu = int(16 * params / 0.5)         # the trained state alone takes half of it
    assert check_job_memory(path, 1, False, "hf", 0.4, gpu_bytes=tiny_gpu)["actor"] == 16 * params
    with pytest.raises(ValueError, match="rollout.backend=vllm"):
        check_job_memory(path, 1, False, "vllm", 0.45, gpu_bytes=tiny_gpu)   # 0.5 + 0.45 + 0.1 > 1
    monkeypatch.setattr(memory, "gpu_total_bytes", lambda: None)     # no nvidia-smi: nothing to check against
    assert check_job_memory(path, 1, True, "vllm", 0.99) is None
