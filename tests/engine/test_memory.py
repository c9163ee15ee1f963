"""The GPU memory plan (engine/models/memory.py) against hand-computed bytes, for Qwen2.5-VL-3B on 80 GiB."""

from __future__ import annotations

import pytest
import torch
from engine_utils import build_tiny, fake_samples, small_cfg

from recipe.fire_vla.engine.models import memory
from recipe.fire_vla.engine.models.memory import (
    GIB,
    ModelShape,
    activation_bytes,
    check_job_memory,
    check_plan,
    count_parameters,
    layer_activation_bytes,
    rank0_plan,
)
from recipe.fire_vla.engine.models.model import load_model_and_processor

QWEN_3B = 3_750_000_000  # Qwen2.5-VL-3B: ~3.75e9 parameters with its vision tower
GPU = 80 * GIB


def test_plan_bytes_by_holder():
    plan = rank0_plan(QWEN_3B, world_size=1, gpu_bytes=GPU, with_teacher=True, vllm_share=0.4)
    assert plan == {
        "actor": 16 * QWEN_3B,
        "activations": 0.0,
        "teacher": 2 * QWEN_3B,
        "vllm": 0.4 * GPU,
        "headroom": 0.1 * GPU,
    }
    # 55.88 + 6.98 + 32 + 8 = 102.86 GiB
    assert sum(plan.values()) / GIB == pytest.approx(102.86, abs=0.01)
    four = rank0_plan(QWEN_3B, world_size=4, gpu_bytes=GPU, with_teacher=True)
    assert four["actor"] == 4 * QWEN_3B and four["vllm"] == 0.0  # 13.97 + 6.98 + 8 = 28.96 GiB


def test_a_plan_that_does_not_fit_names_each_holder_and_the_knobs():
    with pytest.raises(
        ValueError,
        match=r"rank 0 needs 102\.9 GiB \(actor 55\.9, activations 0\.0, teacher 7\.0, "
        r"vllm 32\.0, headroom 8\.0\) of its 80\.0 GiB for the 3B; raise trainer.world_size, "
        r"set trainer.gradient_checkpointing=true, lower trainer.micro_batch_size",
    ):
        check_plan(rank0_plan(QWEN_3B, 1, GPU, True, 0.4), GPU, "the 3B")
    check_plan(rank0_plan(QWEN_3B, 4, GPU, True), GPU, "the 3B")  # 28.96 GiB


def test_parameters_are_counted_from_the_safetensors_headers(tmp_path):
    path = build_tiny(tmp_path / "m", fake_samples(2))
    model, _ = load_model_and_processor(path, dtype=torch.float32)
    assert count_parameters(path) == sum(t.numel() for t in model.state_dict().values())
    with pytest.raises(ValueError, match="no \\*.safetensors"):
        count_parameters(tmp_path)


def test_the_job_check_reads_the_checkpoint_and_skips_an_unknown_gpu(tmp_path, monkeypatch):
    path = build_tiny(tmp_path / "m", fake_samples(2))
    params = count_parameters(path)
    hf, vllm = (
        small_cfg(tmp_path, [f"rollout.backend={b}", "rollout.gpu_memory_utilization=0.45"]) for b in ("hf", "vllm")
    )
    activations = memory.job_activation_bytes(hf, path)
    tiny_gpu = int((16 * params + activations) / 0.5)  # the trained state and activations take half of it
    plan = check_job_memory(hf, path, False, gpu_bytes=tiny_gpu)
    assert plan["actor"] == 16 * params and plan["activations"] == activations > 0
    with pytest.raises(ValueError, match="micro_batch_size=2, gradient_checkpointing=false, rollout.backend=vllm"):
        check_job_memory(vllm, path, False, gpu_bytes=tiny_gpu)  # 0.5 + 0.45 + 0.1 > 1
    monkeypatch.setattr(memory, "gpu_total_bytes", lambda: None)  # no nvidia-smi: nothing to check against
    assert check_job_memory(vllm, path, True) is None


# Qwen2.5-VL-3B's config.json: text 2048 hidden, 256 key/value (2 heads x 128), 11008 MLP, 36 layers,
# 151936 vocabulary; vision 1280 hidden, 3420 MLP, 32 blocks
QWEN_3B_SHAPE = ModelShape(
    hidden=2048,
    kv_hidden=256,
    intermediate=11008,
    layers=36,
    vocab=151936,
    vision_hidden=1280,
    vision_intermediate=3420,
    vision_layers=32,
)
# the paper's micro-batch at its limits: 4 x (3072 prompt + 384 response) tokens, one 196,608-pixel
# image each (1003 patches of 14 x 14)
PAPER_MICRO = dict(samples=4, tokens_per_sample=3072 + 384, response_tokens=384, pixels_per_image=196_608)


def test_activation_bytes_by_hand():
    assert layer_activation_bytes(2048, 256, 11008) == 22 * 2048 + 6 * 256 + 8 * 11008 == 134_656
    assert layer_activation_bytes(1280, 1280, 3420) == 63_200
    # kept: text 13824 tokens x 36 x 134656 = 67,013,443,584; vision 4012 patches x 32 x 63200 =
    # 8,113,868,800; logits 12 x 4 x 384 x 151936 = 2,800,484,352
    full = activation_bytes(QWEN_3B_SHAPE, checkpointing=False, **PAPER_MICRO)
    assert full == 67_013_443_584 + 8_113_868_800 + 2_800_484_352  # 72.58 GiB
    # checkpointed: each block its input (2 x hidden) + one block's worth: text 13824 x (147456 +
    # 134656) = 3,899,916,288; vision 4012 x (81920 + 63200) = 582,221,440
    checkpointed = activation_bytes(QWEN_3B_SHAPE, checkpointing=True, **PAPER_MICRO)
    assert checkpointed == 3_899_916_288 + 582_221_440 + 2_800_484_352  # 6.78 GiB
    assert full / GIB == pytest.approx(72.58, abs=0.01) and checkpointed / GIB == pytest.approx(6.78, abs=0.01)


def test_the_shape_is_read_from_config_json(tmp_path):
    path = build_tiny(tmp_path / "m", fake_samples(2))
    model, _ = load_model_and_processor(path, dtype=torch.float32)
    text, vision = model.config.text_config, model.config.vision_config
    shape = ModelShape.of(path)
    assert (shape.hidden, shape.layers, shape.vocab, shape.vision_layers) == (
        text.hidden_size,
        text.num_hidden_layers,
        text.vocab_size,
        vision.depth,
    )
    assert shape.kv_hidden == text.num_key_value_heads * (text.hidden_size // text.num_attention_heads)


H100, H200 = 81_559 * 2**20, 143_771 * 2**20  # nvidia-smi memory.total (MiB)


@pytest.mark.parametrize(
    "gpu, world_size, vllm_share, checkpointing, total, fits",
    [
        (H100, 1, 0.0, False, 143.40, False),
        (H100, 1, 0.0, True, 77.61, True),
        (H100, 1, 0.4, True, 109.47, False),
        (H100, 4, 0.0, False, 101.50, False),
        (H100, 4, 0.0, True, 35.70, True),
        (H200, 1, 0.0, False, 149.48, False),
        (H200, 1, 0.0, True, 83.68, True),
        (H200, 1, 0.4, True, 139.84, True),
        (H200, 4, 0.0, True, 41.77, True),
    ],
)
def test_the_3b_plans_docs_vllm_md_lists(gpu, world_size, vllm_share, checkpointing, total, fits):
    """docs/vllm.md's "GPU memory" table: computed, not measured (no GPU has run the 3B)."""
    plan = rank0_plan(
        QWEN_3B,
        world_size,
        gpu,
        True,
        vllm_share,
        activation_bytes(QWEN_3B_SHAPE, checkpointing=checkpointing, **PAPER_MICRO),
    )
    assert sum(plan.values()) / GIB == pytest.approx(total, abs=0.01)
    assert (sum(plan.values()) <= gpu) == fits
