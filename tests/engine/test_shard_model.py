"""FSDP2 under bf16 mixed precision (what GPU ranks run), on one gloo rank on CPU: the layers
compute in bf16, the root (embeddings, final norm, lm_head) in fp32, so the logits are fp32."""

from __future__ import annotations

import pytest
import torch
from engine_utils import build_messages, build_tiny, fake_samples

from recipe.fire_vla.engine.models.model import chat_inputs, load_model_and_processor
from recipe.fire_vla.engine.sampling.decode_step import FusedDecoder
from recipe.fire_vla.engine.workers.dist import init_process_group, rendezvous_file, shard_model


@pytest.fixture
def process_group():
    init_process_group(0, 1, rendezvous_file(), "cpu")
    yield
    import torch.distributed as dist

    dist.destroy_process_group()


@pytest.mark.dist
@pytest.mark.parametrize("tied", [False, True])
def test_bf16_layers_give_fp32_logits_from_an_fp32_root(tmp_path, process_group, tied):
    samples = fake_samples(2)
    path = build_tiny(tmp_path / "m", samples)
    reference, processor = load_model_and_processor(path, dtype=torch.float32)
    if tied:  # Qwen2.5-VL-3B ties lm_head to the embeddings: the root holds both
        reference.config.tie_word_embeddings = True
        reference.lm_head.weight = reference.model.language_model.embed_tokens.weight
    batch = chat_inputs(processor, [build_messages(s) for s in samples])
    inputs = {k: batch[k] for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw")}
    with torch.no_grad():
        want = reference(**inputs).logits
    sharded, _ = load_model_and_processor(path, dtype=torch.float32)
    if tied:
        sharded.config.tie_word_embeddings = True
        sharded.lm_head.weight = sharded.model.language_model.embed_tokens.weight
    sharded = shard_model(sharded, "cpu", bf16=True)
    assert FusedDecoder.of(sharded) is None  # sharded weights: decode steps run the model itself
    with torch.no_grad():
        got = sharded(**inputs).logits
    assert got.dtype == torch.float32
    # bf16 layers move the logits a little; an fp32 lm_head adds no rounding of its own (bf16
    # logits of this size would sit on a 2^-7-relative grid)
    gap = (got - want).abs().max().item()
    assert 0 < gap < 0.1, gap
    last = got[:, -1]
    assert not torch.equal(last, last.to(torch.bfloat16).float())
