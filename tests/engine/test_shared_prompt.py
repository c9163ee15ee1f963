"""One prompt forward per group (engine/sampling/shared_prompt.py): the same logits, gradients and samples
as full sequences, on the tiny Qwen2.5-VL with images, left padding and ragged responses."""

import pytest
import torch
from engine_utils import load_tiny_vl
from PIL import Image
from transformers.generation.logits_process import TopPLogitsWarper

from fire_plugin.privileged import PrivilegedLeakError, student_messages, teacher_messages
from recipe.fire_vla.engine.models import model as M
from recipe.fire_vla.engine.sampling import sequences as S
from recipe.fire_vla.engine.sampling.shared_prompt import distinct_prompts, merged_forbidden, pick_tokens

FUTURE = [[1.0, 0.0], [2.0, 0.1], [3.0, 0.2], [4.0, 0.3], [5.0, 0.4], [6.0, 0.5]]


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    model, processor = load_tiny_vl(tmp_path_factory.mktemp("tiny"))
    return model.eval(), processor


def _groups():
    """Two prompts of different lengths (the short one is left-padded), G=3 responses each."""
    short = student_messages("Go.", image=Image.new("RGB", (56, 56), (20, 90, 60)))
    long = student_messages(
        "Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints.",
        image=Image.new("RGB", (56, 56), (200, 40, 60)),
    )
    g = torch.Generator().manual_seed(0)
    responses = [torch.randint(10, 300, (n,), generator=g).tolist() for n in (5, 1, 9, 7, 3, 9)]
    return [short] * 3 + [long] * 3, responses


def test_distinct_prompts_collapse_runs_of_equal_prompts():
    a, b = [{"role": "user", "content": "a"}], [{"role": "user", "content": "b"}]
    prompts, index = distinct_prompts([a, a, list(a), b, b, a])  # equal, not only identical
    assert prompts == [a, b, a] and index.tolist() == [0, 0, 0, 1, 1, 2]
    assert merged_forbidden([("x",), ("y", "x"), (), ("z",), (), ()], index) == [("x", "y"), ("z",), ()]
    assert merged_forbidden(None, index) is None


def test_grouped_logits_and_gradients_equal_the_full_sequences(loaded):
    model, processor = loaded
    messages, responses = _groups()
    model.train()
    batch = S.teacher_forced_batch(processor, messages, responses)
    full = S.response_logits(model, batch)
    (S.token_logprobs(full, batch["response_ids"]) * batch["response_mask"]).sum().backward()
    expected = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    shared, ids, mask = S.grouped_response_logits(model, processor, messages, responses)
    (S.token_logprobs(shared, ids) * mask).sum().backward()
    got = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    model.eval()
    assert torch.equal(ids, batch["response_ids"]) and torch.equal(mask, batch["response_mask"])
    on = mask.bool()
    assert torch.allclose(shared[on], full[on], atol=1e-4, rtol=1e-4), (shared - full)[on].abs().max()
    for name_grad in zip(expected, got):
        assert torch.allclose(*name_grad, atol=1e-5, rtol=1e-4)
    assert any(g.abs().sum() > 0 for g in got)


def test_teacher_prompts_share_their_forward_too(loaded):
    """The teacher's privileged prompts (built per response, equal within a group) collapse as well."""
    model, processor = loaded
    messages, responses = _groups()
    privileged = [teacher_messages(m, FUTURE) for m in messages]  # six separate, equal-per-group lists
    assert len(distinct_prompts(privileged)[0]) == 2
    with torch.no_grad():
        full = S.response_logits(model, S.teacher_forced_batch(processor, privileged, responses, privileged=True))
        shared, _, mask = S.grouped_response_logits(model, processor, privileged, responses, privileged=True)
    assert torch.allclose(shared[mask.bool()], full[mask.bool()], atol=1e-4, rtol=1e-4)
    with pytest.raises(PrivilegedLeakError):  # a student call on the same prompts is refused
        S.grouped_response_logits(model, processor, privileged, responses)


def test_a_group_samples_as_its_prompt_alone_and_greedy_follows_the_full_forward(loaded):
    model, processor = loaded
    messages, _ = _groups()
    greedy = S.Sampling(temperature=0.0, max_new_tokens=10, seed=0)
    together = [r.token_ids for r in S.generate(model, processor, messages, greedy)]
    alone = [r.token_ids for r in S.generate(model, processor, [messages[0]], greedy)]
    assert together[:3] == alone * 3 and together[3:] == [together[3]] * 3
    with torch.no_grad():  # each greedy token is the argmax of the full sequence's logits
        logits = S.response_logits(model, S.teacher_forced_batch(processor, messages, together))
    banned = torch.tensor(S.vision_token_ids(processor.tokenizer))
    for row, ids in enumerate(together):
        picked = logits[row, : len(ids)].index_fill(-1, banned, float("-inf")).argmax(-1)
        assert picked.tolist() == ids
    sampled = S.Sampling(temperature=1.0, max_new_tokens=10, seed=3)
    first = [r.token_ids for r in S.generate(model, processor, messages, sampled)]
    assert first == [r.token_ids for r in S.generate(model, processor, messages, sampled)]  # seeded
    assert len({tuple(ids) for ids in first[:3]}) > 1  # the copies draw their own samples


def test_top_p_keeps_hfs_nucleus():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(64, 50, generator=g) * 3
    for top_p in (0.1, 0.5, 0.9):
        warped = TopPLogitsWarper(top_p)(None, logits.clone())
        kept = torch.isfinite(warped)
        draws = torch.stack([pick_tokens(logits, 1.0, top_p, None, g) for _ in range(200)], 1)
        assert kept.gather(1, draws).all()  # never outside HF's nucleus
        assert (kept.sum(1) == 1).any() or draws.unique().numel() > 1
    banned = torch.tensor([int(logits[0].argmax())])
    assert int(pick_tokens(logits[:1], 0.0, 1.0, banned, g)) == int(logits[0].topk(2).indices[1])


def test_prompts_encoded_once_collate_to_the_batch_chat_inputs_gives(loaded):
    """SFT's prompt cache: each prompt encoded on its own (under the leak guard), then left-padded
    together, is chat_inputs' batch of them: ids, masks, token types, pixels and grids."""
    _, processor = loaded
    messages, _ = _groups()
    messages = messages[2:5]  # short, long, long: padding on the first
    forbidden = [("7.99",)] * 3
    batch = S._model_inputs(M.chat_inputs(processor, messages, forbidden=forbidden))
    collated = S.collate_prompts(S.encode_prompts(processor, messages, forbidden), processor.tokenizer.pad_token_id)
    assert collated.keys() == batch.keys() and bool((batch["attention_mask"] == 0).any())
    for key in batch:
        assert torch.equal(collated[key], batch[key]), key
    with pytest.raises(PrivilegedLeakError):
        S.encode_prompts(processor, [teacher_messages(messages[0], FUTURE)], [()])
