"""The last layer on the kept columns only (engine/models/tail_queries.py): the full forward's logits
and gradients on the tiny Qwen2.5-VL with images, left-padded prompts and ragged responses, and the
plain forward wherever it does not apply."""

import pytest
import torch
from engine_utils import assert_same_grads, grads_of, load_tiny_vl
from PIL import Image

from fire_plugin.privileged import student_messages
from recipe.fire_vla.engine.models.tail_queries import last_layer_tail
from recipe.fire_vla.engine.sampling import sequences as S


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    model, processor = load_tiny_vl(tmp_path_factory.mktemp("tiny"))
    return model.train(), processor


def _batch(processor, padded: bool):
    texts = ["Go.", "Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints."] if padded else ["Go.", "Up."]
    messages = [
        student_messages(t, image=Image.new("RGB", (56, 56), (20 + 90 * i, 90, 60))) for i, t in enumerate(texts)
    ]
    g = torch.Generator().manual_seed(0)
    lengths = (5, 9) if padded else (6, 6)
    return S.teacher_forced_batch(
        processor, messages, [torch.randint(10, 300, (n,), generator=g).tolist() for n in lengths]
    )


def _logits_and_grads(model, batch, tail: bool):
    width = batch["response_ids"].shape[1]
    inputs = S._model_inputs(batch)
    if tail:
        with last_layer_tail(model, width + 1):
            logits = model(**inputs, logits_to_keep=width + 1, use_cache=False).logits
    else:
        logits = model(**inputs, logits_to_keep=width + 1, use_cache=False).logits
    (logits.square() * torch.linspace(0.5, 2.0, logits.shape[-1])).sum().backward()
    return logits.detach(), grads_of(model)


@pytest.mark.parametrize("padded", [True, False], ids=["left-padded, ragged", "no padding"])
def test_the_tail_forward_gives_the_full_forwards_logits_and_gradients(loaded, padded):
    model, processor = loaded
    batch = _batch(processor, padded)
    assert bool((batch["attention_mask"] == 0).any()) is padded
    full, expected = _logits_and_grads(model, batch, tail=False)
    tail, got = _logits_and_grads(model, batch, tail=True)
    torch.testing.assert_close(tail, full, rtol=1e-5, atol=1e-5)
    assert_same_grads(got, expected)
    assert expected["model.language_model.layers.0.mlp.up_proj.weight"].abs().sum() > 0


def test_the_wrapper_is_gone_after_the_block(loaded):
    model, processor = loaded
    layer = model.model.language_model.layers[-1]
    with last_layer_tail(model, 3):
        assert "forward" in vars(layer)
    assert "forward" not in vars(layer)
    with pytest.raises(RuntimeError, match="boom"), last_layer_tail(model, 3):
        raise RuntimeError("boom")
    assert "forward" not in vars(layer)


def test_under_gradient_checkpointing_the_last_layer_runs_whole(loaded):
    """Its backward recomputes the layer after the block has ended: the wrapper must not be there
    for some of the calls only."""
    model, _ = loaded
    layer = model.model.language_model.layers[-1]
    new = hasattr(model, "activation_checkpointing_enable")  # transformers 5.27; 5.10 has the old names
    (model.activation_checkpointing_enable if new else model.gradient_checkpointing_enable)()
    try:
        with last_layer_tail(model, 3):
            assert "forward" not in vars(layer)
    finally:
        (model.activation_checkpointing_disable if new else model.gradient_checkpointing_disable)()
    with last_layer_tail(model, 3):
        assert "forward" in vars(layer)


def test_response_logits_runs_through_the_tail_forward(loaded, monkeypatch):
    model, processor = loaded
    batch = _batch(processor, padded=True)
    seen = []
    real = S.last_layer_tail

    def spy(m, keep):
        seen.append(keep)
        return real(m, keep)

    monkeypatch.setattr(S, "last_layer_tail", spy)
    with torch.no_grad():
        logits = S.response_logits(model, batch)
    assert seen == [batch["response_ids"].shape[1] + 1] and logits.shape[1] == batch["response_ids"].shape[1]
