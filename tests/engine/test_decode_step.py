"""The fused decode step (engine/sampling/decode_step.py): the logits the HF model's own decode step gives,
on the tiny Qwen2.5-VL with image prompts and left padding, before and after rows leave; and the
models it does not compute exactly (sharded weights, another family) get no fused step."""

import copy

import pytest
import torch
from engine_utils import build_tiny, fake_samples
from PIL import Image

from fire_plugin.privileged import student_messages
from recipe.fire_vla.engine.models import model as M
from recipe.fire_vla.engine.sampling import shared_prompt as SP
from recipe.fire_vla.engine.sampling.decode_step import FusedDecoder
from recipe.fire_vla.engine.sampling.prefix_attention import DecodeState, decode_step
from recipe.fire_vla.engine.sampling.sequences import _model_inputs


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    samples = fake_samples(8)
    model, processor = M.load_model_and_processor(
        build_tiny(tmp_path_factory.mktemp("tiny") / "m", samples), max_pixels=56 * 56, min_pixels=28 * 28
    )
    with torch.no_grad():  # a random model's biases start at 0: make every term count
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model.eval(), processor


def _start(model, processor, rows_per_prompt: int):
    prompts = [
        student_messages("Go.", image=Image.new("RGB", (56, 56), (20, 90, 60))),
        student_messages(
            "Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints.",
            image=Image.new("RGB", (56, 56), (200, 40, 60)),
        ),
    ]
    inputs = _model_inputs(M.chat_inputs(processor, prompts))
    assert inputs["attention_mask"][0].min() == 0  # the short prompt is left-padded
    index = torch.arange(2).repeat_interleave(rows_per_prompt)
    positions, next_position, mrope = SP.prompt_positions(model, inputs)
    assert mrope
    with torch.no_grad():
        out = model(**inputs, position_ids=positions, use_cache=True, logits_to_keep=1)
    state = DecodeState.start(SP._output_cache(out), inputs["attention_mask"], index, max_new_tokens=8)
    return state, next_position.index_select(0, index)


def test_fused_steps_give_the_models_own_logits_before_and_after_rows_leave(loaded):
    model, processor = loaded
    fused = FusedDecoder.of(model)
    assert fused is not None
    ours, position = _start(model, processor, 3)
    theirs = copy.deepcopy(ours)
    g = torch.Generator().manual_seed(0)
    for step in range(6):
        if step == 3:  # rows 1 and 4 finished and leave
            keep = torch.tensor([0, 2, 3, 5])
            ours.keep(keep), theirs.keep(keep)
            position = position[keep]
        ids = torch.randint(10, 300, (len(position), 1), generator=g)
        positions = (position + step).unsqueeze(0).expand(3, -1, -1)
        with torch.no_grad():
            want = decode_step(model, theirs, ids, positions)
        got = fused.step(ours, ids, positions)
        torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
        assert ours.filled == theirs.filled == step + 1


def test_greedy_samples_are_the_same_through_either_step(loaded, monkeypatch):
    model, processor = loaded
    messages = [student_messages("Go.", image=Image.new("RGB", (56, 56), (20, 90, 60)))] * 2
    inputs = {k: v for k, v in _model_inputs(M.chat_inputs(processor, messages[:1])).items()}
    kwargs = dict(
        temperature=0.0,
        top_p=1.0,
        max_new_tokens=12,
        eos_ids=[M.generation_eos_ids(processor.tokenizer)[0]],
        pad_id=processor.tokenizer.pad_token_id,
    )
    fused = SP.sample(model, inputs, torch.tensor([0, 0]), **kwargs)
    monkeypatch.setattr(FusedDecoder, "of", classmethod(lambda cls, m: None))
    assert SP.sample(model, inputs, torch.tensor([0, 0]), **kwargs) == fused


def test_rotary_tables_per_mrope_axis_are_merged_as_the_model_merges_them(loaded, monkeypatch):
    """transformers 5.10 (the engines venv, where the steps above run against its own attention)
    returns one table per mrope axis; merged by section they are the tables 5.27's rotary gives."""
    model, _ = loaded
    fused = FusedDecoder.of(model)
    h = torch.zeros(2, model.config.get_text_config().hidden_size)
    positions = torch.tensor([[[5], [6]], [[7], [8]], [[9], [11]]])  # [3, B, 1]: t, h, w differ
    want = fused.rotary(h, positions)
    if want[0].dim() != 3:
        pytest.skip("this transformers returns per-axis tables: the decode steps above check the merge")
    per_axis = [torch.stack([fused.rotary(h, positions[a].expand(3, -1, -1))[i] for a in range(3)]) for i in (0, 1)]
    monkeypatch.setattr(fused, "rotary", lambda *_: tuple(per_axis))
    for got, table in zip(fused._rotary(h, positions), want):
        torch.testing.assert_close(got, table, atol=0, rtol=0)


def test_no_fused_step_for_another_model(loaded):
    """Sharded (FSDP2) weights are checked in test_shard_model.py."""
    model, _ = loaded
    other = copy.deepcopy(model)
    other.config.get_text_config().hidden_act = "gelu"
    assert FusedDecoder.of(other) is None
    unsectioned = copy.deepcopy(model)
    unsectioned.config.get_text_config().rope_parameters.pop("mrope_section")
    assert FusedDecoder.of(unsectioned) is None
    assert FusedDecoder.of(torch.nn.Linear(2, 2)) is None
