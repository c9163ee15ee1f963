"""stage=pretrain (engine/training/pretrain.py): its data, its loss masks, and the stage itself run
through the command for a few steps: resumed bit for bit, refused when the experiment changes, its
model a stock HF directory."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from recipe.fire_vla.__main__ import run_command
from recipe.fire_vla.engine.training import pretrain

# a seconds-sized pretraining: the smoke preset's model, small batches
FEW = [
    "stage=pretrain",
    "preset=smoke",
    "pretrain.induction_batch=4",
    "pretrain.induction_length=32",
    "pretrain.reading_batch=2",
    "pretrain.check_samples=4",
    "pretrain.corpus_scenes=1",
    "pretrain.save_every=1",
    "trainer.logger=[]",
]


def test_induction_batch_is_segments_each_followed_by_its_copy():
    ids, second = pretrain.induction_batch(np.random.default_rng(0), 8, 64, 40)
    assert ids.shape == second.shape == (8, 64)
    assert ids.min() >= pretrain.INDUCTION_FIRST_ID and ids.max() < pretrain.INDUCTION_FIRST_ID + 40
    for row, marks in zip(ids.tolist(), second.tolist()):
        pos = 0
        while pos < 64:  # walk the segments: n distinct tokens, then the same n again (cut at the end)
            # a segment's tokens are distinct, so its copy starts where its first token comes back
            n = row.index(row[pos], pos + 1) - pos if row[pos] in row[pos + 1 :] else 64 - pos
            seg = row[pos : pos + n]
            assert len(set(seg)) == len(seg)
            copy = row[pos + n : pos + 2 * n]
            assert copy == seg[: len(copy)]
            # marked: the copy's tokens after its first one, and nothing in the first occurrence
            assert marks[pos : pos + n + 1] == [False] * len(marks[pos : pos + n + 1])
            assert all(marks[pos + n + 1 : pos + n + len(copy)])
            pos += n + len(copy)
    assert 0.3 < second.float().mean() < 0.5


def test_reading_examples_copy_the_priv_block_into_the_answer():
    corpus = pretrain.Corpus.generate(1, 0)
    messages, targets = pretrain.reading_examples(np.random.default_rng(3), corpus, corpus.words(), 12)
    kinds = set()
    for msgs, target in zip(messages, targets):
        text = msgs[-1]["content"][-1]["text"]
        assert text.startswith("<priv>") and text.endswith("</priv>")
        assert not any(p.get("type") == "image" for m in msgs for p in m["content"])
        block = text[len("<priv>") : -len("</priv>")]
        assert target.endswith(f"<answer>{block}</answer>")
        kinds.add((block.count("("), block.split(")")[0].count(",") + 1))
    assert kinds == {(6, 2), (8, 3)}  # both tasks


def _tiny(tmp_path):
    from tests.engine_utils import load_tiny_vl

    return load_tiny_vl(tmp_path / "m")


def test_answer_nll_is_the_mean_over_the_answer_tokens_only(tmp_path):
    model, processor = _tiny(tmp_path)
    corpus = pretrain.Corpus.generate(1, 0)
    messages, targets = pretrain.check_examples(corpus, 2)
    got = pretrain.answer_nll(model, processor, messages, targets)
    tok = processor.tokenizer
    for k, (msgs, target) in enumerate(zip(messages, targets)):
        prompt = processor.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)
        ids = tok.encode(prompt, add_special_tokens=False)
        response = tok.encode(target, add_special_tokens=False) + [tok.convert_tokens_to_ids("<|im_end|>")]
        full = torch.tensor([ids + response])
        with torch.no_grad():
            logp = torch.log_softmax(model(input_ids=full).logits[0, :-1].float(), -1)
        start = len(ids) + response.index(tok.convert_tokens_to_ids("<answer>")) + 1
        nll = [-logp[t - 1, full[0, t]].item() for t in range(start, full.shape[1])]
        assert got[k].item() == pytest.approx(np.mean(nll), rel=1e-4, abs=1e-5)


def _weights(run):
    return load_file(str(run / "pretrain" / "model" / "model.safetensors"))


def test_the_stage_resumes_bit_for_bit_and_refuses_a_changed_experiment(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    steps = ["pretrain.induction_steps=2", "pretrain.reading_target=100"]
    summary = run_command([*FEW, f"run_dir={whole}", *steps, "pretrain.reading_steps=2"])
    assert summary["steps"] == 4 and summary["induction_steps"] == 2 and summary["reading_steps"] == 2
    # stopped after the first reading step: the check fails at a target of 0, the checkpoint stays
    with pytest.raises(ValueError, match=r"reading check did not pass.*pretrain\.reading_target=0.*resumes from"):
        run_command(
            [
                *FEW,
                f"run_dir={parts}",
                "pretrain.induction_steps=2",
                "pretrain.reading_steps=1",
                "pretrain.reading_target=0",
            ]
        )
    assert sorted(p.name for p in (parts / "pretrain" / "checkpoints").iterdir()) == ["step_2", "step_3"]
    # a longer budget resumes from it (budgets and targets may change); the result is the whole run's
    again = run_command([*FEW, f"run_dir={parts}", *steps, "pretrain.reading_steps=2"])
    assert again["steps"] == 4
    a, b = _weights(whole), _weights(parts)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(line) for line in (parts / "pretrain" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2, 3]
    assert [r["phase"] for r in rows] == ["induction"] * 2 + ["reading"] * 2
    # finished: skipped; with a setting that changes the experiment: refused, naming both values
    assert run_command([*FEW, f"run_dir={parts}", *steps, "pretrain.reading_steps=2"])["steps"] == 4
    with pytest.raises(ValueError, match=r"pretrain\.reading_lr 0\.001 -> 0\.5"):
        run_command([*FEW, f"run_dir={parts}", *steps, "pretrain.reading_lr=0.5"])
    fresh = run_command([*FEW, f"run_dir={parts}", *steps, "pretrain.reading_steps=1", "trainer.resume=never"])
    assert fresh["steps"] == 3
    # the model is a stock directory with its card (AutoProcessor needs torchvision: tests/vllm_cpu)
    from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

    model_dir = whole / "pretrain" / "model"
    AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
    AutoModelForImageTextToText.from_pretrained(model_dir, local_files_only=True)
    assert json.loads((model_dir / pretrain.PROVENANCE_FILE).read_text())["steps"] == 4
    card = (model_dir / "README.md").read_text()
    assert "stage=pretrain" in card and "reading check" in card and "tokens" in card


def test_sft_reading_mix_reads_the_teacher_context_in_its_share_of_rows(tmp_path):
    """sft.reading_mix: round(mix x batch) rows of each step read their sample's c^T (the same target),
    drawn from (seed, step); 0 is student-only SFT."""
    from engine_utils import fake_samples, fake_task, load_tiny_vl

    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.engine.training.schedule import derive_seed
    from recipe.fire_vla.engine.training.sft import _SFTData, reading_rows

    assert reading_rows(8, 0.0, 1) == set() and len(reading_rows(8, 0.25, 1)) == 2 and len(reading_rows(8, 1.0, 3)) == 8
    assert reading_rows(8, 0.5, 7) == reading_rows(8, 0.5, 7) != reading_rows(8, 0.5, 8)
    _, processor = load_tiny_vl(tmp_path)
    samples = fake_samples(4)
    cfg = as_config(compose_config(["preset=smoke", "sft.reading_mix=0.5", "rollout.max_response_tokens=200"]))
    data = _SFTData.of(cfg, fake_task(), processor, samples)
    priv = processor.tokenizer.convert_tokens_to_ids("<priv>")
    for step in range(3):
        batch = data.batch([0, 1, 2, 3], step)
        reads = {r for r in range(4) if (batch["input_ids"][r, : batch["prompt_len"]] == priv).any()}
        assert reads == reading_rows(4, 0.5, derive_seed(data.seed, step=step))
    plain = _SFTData.of(
        as_config(compose_config(["preset=smoke", "rollout.max_response_tokens=200"])), fake_task(), processor, samples
    )
    assert plain.teacher is None and not (plain.batch([0, 1, 2, 3])["input_ids"] == priv).any()
