"""Causal attention in query chunks (engine/models/causal_chunks.py): SDPA's outputs and gradients,
on hand-made attention inputs and on the tiny Qwen2.5-VL's training forward, and SDPA's own
attention wherever the chunks do not apply."""

from types import SimpleNamespace

import pytest
import torch
from engine_utils import assert_same_grads, grads_of, load_tiny_vl
from PIL import Image
from transformers.integrations.sdpa_attention import sdpa_attention_forward

from fire_plugin.privileged import student_messages
from recipe.fire_vla.engine.models import causal_chunks as C
from recipe.fire_vla.engine.sampling import sequences as S


def test_chunk_bounds_split_the_rows_into_near_equal_chunks_of_at_least_chunk_rows():
    assert C.chunk_bounds(335, 100) == [0, 112, 223, 335]
    assert C.chunk_bounds(200, 100) == [0, 100, 200]
    assert C.chunk_bounds(199, 100) == [0, 199]
    assert C.chunk_bounds(3, 100) == [0, 3]


def _attention_inputs(padded: bool, past: int):
    g = torch.Generator().manual_seed(0)
    rows, heads, kv_heads, dim = 2, 6, 2, 8
    q_len = 13
    keys = past + q_len
    q = torch.randn(rows, heads, q_len, dim, generator=g, requires_grad=True)
    k = torch.randn(rows, kv_heads, keys, dim, generator=g, requires_grad=True)
    v = torch.randn(rows, kv_heads, keys, dim, generator=g, requires_grad=True)
    if not padded:
        return q, k, v, None
    causal = torch.arange(keys)[None, :] <= torch.arange(past, keys)[:, None]
    mask = causal.expand(rows, 1, q_len, keys).clone()
    mask[1, :, :, : past + 4] = False  # row 1: left padding over the first columns
    mask[1, :, :4, :] = causal[:4]  # ... whose own rows still see something (as HF's masks do)
    return q, k, v, mask


@pytest.mark.parametrize(
    "padded, past", [(True, 5), (True, 0), (False, 0)], ids=["padded, after a cache", "padded", "no mask"]
)
def test_chunked_attention_gives_sdpas_outputs_and_gradients(monkeypatch, padded, past):
    monkeypatch.setattr(C, "CHUNK", 4)  # 13 rows -> chunks of 4, 5 and 4
    module = SimpleNamespace(is_causal=True, num_key_value_groups=3, training=True)
    results = []
    for fn in (sdpa_attention_forward, C.attention):
        q, k, v, mask = _attention_inputs(padded, past)
        out, _ = fn(module, q, k, v, mask, dropout=0.0, scaling=0.3)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        results.append((out.detach(), q.grad, k.grad, v.grad))
    for got, expected in zip(results[1], results[0]):
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_a_chunk_sees_only_keys_up_to_its_last_row(monkeypatch):
    monkeypatch.setattr(C, "CHUNK", 4)
    calls = []

    def spy(q, k, v, attn_mask=None, **kwargs):
        calls.append((q.shape[2], k.shape[2], tuple(attn_mask.shape)))
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, **kwargs)

    monkeypatch.setattr(C, "F", SimpleNamespace(scaled_dot_product_attention=spy))
    q, k, v, mask = _attention_inputs(padded=True, past=5)
    C.attention(SimpleNamespace(is_causal=True), q, k, v, mask)
    # 13 rows after 5 cached keys: chunks of 4, 5 and 4 rows (13 // 4 = 3 chunks), each up to its last row
    assert calls == [(4, 9, (2, 1, 4, 9)), (5, 14, (2, 1, 5, 14)), (4, 18, (2, 1, 4, 18))]


def test_short_or_non_causal_attention_is_sdpas_own(monkeypatch):
    calls = []
    monkeypatch.setattr(C, "sdpa_attention_forward", lambda *a, **k: calls.append(a[0]) or ("sdpa", None))
    q, k, v, mask = _attention_inputs(padded=True, past=0)
    causal, bidirectional = SimpleNamespace(is_causal=True), SimpleNamespace(is_causal=False)
    assert C.attention(causal, q, k, v, mask)[0] == "sdpa"  # 13 rows < 2 chunks of CHUNK
    monkeypatch.setattr(C, "CHUNK", 4)
    assert C.attention(bidirectional, q, k, v, mask)[0] == "sdpa"
    assert C.attention(causal, q, k, v, mask[..., :-1])[0] == "sdpa"  # a mask that is not over the keys
    assert C.attention(causal, q, k, v, mask[:, :, -1:])[0] == "sdpa"  # one mask row for every query
    assert calls == [causal, bidirectional, causal, causal]


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    model, processor = load_tiny_vl(tmp_path_factory.mktemp("tiny"))
    return model.train(), processor


def _batch(processor):
    texts = ["Go.", "Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints."]
    messages = [
        student_messages(t, image=Image.new("RGB", (56, 56), (20 + 90 * i, 90, 60))) for i, t in enumerate(texts)
    ]
    g = torch.Generator().manual_seed(0)
    return S.teacher_forced_batch(
        processor, messages, [torch.randint(10, 300, (n,), generator=g).tolist() for n in (5, 9)]
    )


def _logits_and_grads(model, batch):
    logits = S.response_logits(model, batch)
    (logits.square() * torch.linspace(0.5, 2.0, logits.shape[-1])).sum().backward()
    return logits.detach(), grads_of(model)


def test_the_training_forward_in_chunks_gives_the_plain_forwards_logits_and_gradients(loaded, monkeypatch):
    model, processor = loaded
    batch = _batch(processor)
    assert bool((batch["attention_mask"] == 0).any())
    monkeypatch.setattr(C, "CHUNK", 1 << 20)  # every attention too short for two chunks: SDPA's own
    full, expected = _logits_and_grads(model, batch)
    calls = []
    real = C.F.scaled_dot_product_attention
    monkeypatch.setattr(C, "CHUNK", 8)
    monkeypatch.setattr(
        C, "F", SimpleNamespace(scaled_dot_product_attention=lambda *a, **k: calls.append(1) or real(*a, **k))
    )
    chunked, got = _logits_and_grads(model, batch)
    assert len(calls) > 2 * len(model.model.language_model.layers)  # the chunks ran, in every layer
    torch.testing.assert_close(chunked, full, rtol=1e-5, atol=1e-5)
    assert_same_grads(got, expected)
    assert model.config.get_text_config()._attn_implementation == "sdpa"


def test_the_switch_is_undone_after_the_block_and_skipped_under_checkpointing(loaded):
    model, _ = loaded
    config = model.config.get_text_config()
    with C.query_chunked_attention(model):
        assert config._attn_implementation == C.NAME
    assert config._attn_implementation == "sdpa"
    with pytest.raises(RuntimeError, match="boom"), C.query_chunked_attention(model):
        raise RuntimeError("boom")
    assert config._attn_implementation == "sdpa"
    new = hasattr(model, "activation_checkpointing_enable")  # transformers 5.27; 5.10 has the old names
    (model.activation_checkpointing_enable if new else model.gradient_checkpointing_enable)()
    try:
        with C.query_chunked_attention(model):
            assert config._attn_implementation == "sdpa"
    finally:
        (model.activation_checkpointing_disable if new else model.gradient_checkpointing_disable)()
