"""The patch embedding as a matmul (engine/models/patch_embed.py): the convolution's outputs and
gradients on the tiny Qwen2.5-VL's vision tower, and the convolution itself where it is not one
product per patch."""

import pytest
import torch
from engine_utils import load_tiny_vl
from PIL import Image

from fire_plugin.privileged import student_messages
from recipe.fire_vla.engine.models import model as M
from recipe.fire_vla.engine.models.patch_embed import patch_embed_as_matmul
from recipe.fire_vla.engine.sampling import sequences as S


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    m, _ = load_tiny_vl(tmp_path_factory.mktemp("tiny"), n_samples=2)
    return m.train()


def _run(embed, patches):
    x = patches.clone().requires_grad_(True)
    out = embed(x)
    (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
    grads = (x.grad, embed.proj.weight.grad.clone())
    embed.proj.weight.grad = None
    return out.detach(), grads


def test_the_matmul_gives_the_convolutions_outputs_and_gradients(model):
    embed = model.model.visual.patch_embed
    patches = torch.randn(40, embed.proj.weight[0].numel(), generator=torch.Generator().manual_seed(0))
    conv, conv_grads = _run(embed, patches)
    with patch_embed_as_matmul(model):
        assert "forward" in vars(embed)
        flat, flat_grads = _run(embed, patches)
    assert "forward" not in vars(embed)
    torch.testing.assert_close(flat, conv, rtol=1e-5, atol=1e-5)
    for got, expected in zip(flat_grads, conv_grads):
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_a_convolution_that_is_not_one_product_per_patch_runs_as_before(model, monkeypatch):
    embed = model.model.visual.patch_embed
    monkeypatch.setattr(embed.proj, "padding", (1, 0, 0))
    with patch_embed_as_matmul(model):
        assert "forward" not in vars(embed)
    with pytest.raises(RuntimeError, match="boom"), patch_embed_as_matmul(model.model.language_model):
        raise RuntimeError("boom")  # no vision tower: nothing to replace, and the error passes through


def test_the_teacher_forced_forwards_run_the_matmul(model, monkeypatch):
    seen = []
    real = S.patch_embed_as_matmul
    monkeypatch.setattr(S, "patch_embed_as_matmul", lambda m: seen.append(m) or real(m))
    processor = M.load_processor(model.name_or_path, max_pixels=56 * 56, min_pixels=28 * 28)
    messages = [student_messages("Go.", image=Image.new("RGB", (56, 56), (20, 90, 60)))]
    ids = processor.tokenizer.encode("x=1.0", add_special_tokens=False)
    with torch.no_grad():
        S.response_logits(model, S.teacher_forced_batch(processor, messages, [ids]))
        S.grouped_response_logits(model, processor, messages * 2, [ids, ids[:1]])
    assert seen == [model, model]
