"""The rows' common text prefix run once (engine/models/common_prefix.py): where it starts and ends,
and the full forward's logits and gradients through ``response_logits`` (with the last-layer tail)
on the tiny Qwen2.5-VL with images, left-padded prompts and ragged responses."""

import pytest
import torch
from engine_utils import assert_same_grads, grads_of, load_tiny_vl
from PIL import Image

from fire_plugin.privileged import student_messages
from recipe.fire_vla.engine.models import common_prefix as CP
from recipe.fire_vla.engine.sampling import sequences as S


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    model, processor = load_tiny_vl(tmp_path_factory.mktemp("tiny"))
    return model.train(), processor


def test_the_common_prefix_starts_after_each_rows_padding_and_stops_at_an_image_or_the_kept_columns():
    ids = torch.tensor([[0, 0, 5, 6, 7, 8, 9, 1, 2], [5, 6, 7, 3, 9, 9, 9, 1, 2]])
    mask = torch.tensor([[0, 0, 1, 1, 1, 1, 1, 1, 1], [1] * 9])
    types = torch.zeros_like(ids)
    assert CP.common_prefix_length(ids, mask, types, keep=2) == 3  # 5 6 7, then 8 vs 3
    assert CP.common_prefix_length(ids, mask, None, keep=2) == 3
    types[1, 2] = 1  # an image placeholder: its embedding is its own row's
    assert CP.common_prefix_length(ids, mask, types, keep=2) == 2
    same = torch.tensor([[5, 6, 7, 8], [5, 6, 7, 8]])
    assert CP.common_prefix_length(same, torch.ones_like(same), None, keep=1) == 3  # not into the kept column
    assert CP.common_prefix_length(same[:1], torch.ones_like(same[:1]), None, keep=1) == 0  # one row: nothing shared


def test_moving_the_padding_after_the_prefix_keeps_every_real_token_in_order():
    ids = torch.tensor([[0, 0, 5, 6, 7, 8], [5, 6, 7, 3, 4, 1]])
    starts = torch.tensor([2, 0])
    assert CP._prefix_first(ids, starts, 2).tolist() == [[5, 6, 0, 0, 7, 8], [5, 6, 7, 3, 4, 1]]


def _batch(processor):
    texts = ["Go.", "Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints.", "Stop at the light."]
    messages = [
        student_messages(t, image=Image.new("RGB", (56, 56), (20 + 70 * i, 90, 60))) for i, t in enumerate(texts)
    ]
    g = torch.Generator().manual_seed(0)
    responses = [torch.randint(10, 300, (n,), generator=g).tolist() for n in (5, 9, 1)]
    return S.teacher_forced_batch(processor, messages, responses)


def _logits_and_grads(model, batch, shared: bool, monkeypatch):
    if not shared:
        monkeypatch.setattr(S, "MIN_PREFIX", 10**9)
    logits = S.response_logits(model, batch)
    monkeypatch.undo()
    (S.token_logprobs(logits, batch["response_ids"]) * batch["response_mask"]).sum().backward()
    return logits.detach(), grads_of(model)


def test_response_logits_with_the_prefix_run_once_equal_the_full_forwards(loaded, monkeypatch):
    model, processor = loaded
    batch = _batch(processor)
    inputs = S._model_inputs(batch)
    keep = batch["response_ids"].shape[1] + 1
    prefix = CP.common_prefix_length(inputs["input_ids"], inputs["attention_mask"], inputs["mm_token_type_ids"], keep)
    assert prefix >= CP.MIN_PREFIX and bool((batch["attention_mask"] == 0).any())
    calls = []
    real = CP.prefix_shared_logits
    monkeypatch.setattr(S, "prefix_shared_logits", lambda *a: calls.append(a[3]) or real(*a))
    shared, got = _logits_and_grads(model, batch, shared=True, monkeypatch=monkeypatch)
    assert calls == [prefix]
    full, expected = _logits_and_grads(model, batch, shared=False, monkeypatch=monkeypatch)
    torch.testing.assert_close(shared, full, rtol=1e-5, atol=1e-5)
    assert_same_grads(got, expected)
    assert expected["model.language_model.embed_tokens.weight"].abs().sum() > 0


def test_a_single_row_runs_the_plain_forward(loaded, monkeypatch):
    model, processor = loaded
    batch = _batch(processor)
    ok = processor.tokenizer.encode("ok", add_special_tokens=False)
    one = S.teacher_forced_batch(processor, [student_messages("Go.", image=Image.new("RGB", (56, 56)))], [ok])
    monkeypatch.setattr(S, "prefix_shared_logits", lambda *a: pytest.fail("no rows to share with"))
    with torch.no_grad():
        assert S.response_logits(model, one).shape[:2] == (1, len(ok))
    assert batch["input_ids"].shape[0] == 3
