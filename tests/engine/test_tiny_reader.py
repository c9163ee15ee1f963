"""The shipped reading base (recipe/fire_vla/assets/tiny_reader, model.tiny_base=reader): a stock HF
directory that reads its <priv> context, as its card says, with one tokenizer for both tasks."""

import json

import numpy as np
import pytest
import torch

from recipe.fire_vla.config import TINY_READER
from recipe.fire_vla.engine.training import pretrain


def test_the_shipped_reader_loads_in_stock_transformers_and_passes_its_reading_check():
    from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

    from recipe.fire_vla.engine.models.model import load_processor

    AutoTokenizer.from_pretrained(TINY_READER, local_files_only=True)
    AutoImageProcessor.from_pretrained(TINY_READER, local_files_only=True)
    model = AutoModelForImageTextToText.from_pretrained(TINY_READER, local_files_only=True, dtype=torch.float32)
    done = json.loads((TINY_READER / pretrain.PROVENANCE_FILE).read_text())
    # held-out prompts of both tasks (the stage's own held-out seed), a few of each, in seconds
    messages, targets = pretrain.check_examples(pretrain.Corpus.generate(1, done["seed"] + 1), 8)
    check = pretrain.reading_check(model, load_processor(TINY_READER), messages, targets, batch_size=8)
    assert check["reading_nll"] <= done["reading_target"] == 0.1, check
    card = (TINY_READER / "README.md").read_text()
    for text in ("stage=pretrain", "commit", "tokens", "wall time", "reading check"):
        assert text in card, text


@pytest.mark.parametrize("task", ["driving", "reaching"])
def test_both_tasks_text_tokenizes_with_the_shipped_tokenizer(task):
    from transformers import AutoTokenizer

    from recipe.fire_vla.tasks import make_task

    tok = AutoTokenizer.from_pretrained(TINY_READER, local_files_only=True)
    corpus = dict((t.name, samples) for t, samples in pretrain.Corpus.generate(1, 123).tasks)
    t = make_task(
        {"name": "driving"}
        if task == "driving"
        else {"name": "reaching", "reward": "reaching_3d", "num_points": 8, "dim": 3}
    )
    for text in t.text_corpus(corpus[task][:4], include_privileged=True):
        ids = tok.encode(text, add_special_tokens=False)
        assert tok.decode(ids) == text
        assert len(ids) < 0.75 * len(text)  # merges of the task's own words (digits stay single, as in Qwen)
    for tag in ("<answer>", "</answer>", "<priv>", "</priv>"):
        assert len(tok.encode(tag, add_special_tokens=False)) == 1


def test_the_reader_is_the_default_base_and_its_sizes_are_fixed():
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.pipeline import prepare_base_model
    from recipe.fire_vla.validation import validate_config

    cfg = as_config(compose_config(["stage=sft"]))
    assert cfg.model.tiny_base == "reader"
    assert prepare_base_model(cfg, None, None, {}) == str(TINY_READER)
    with pytest.raises(ValueError, match=r"model.tiny_hidden: 128, but the shipped reading base .* has 192"):
        validate_config(compose_config(["stage=sft", "model.tiny_hidden=128"]))
    validate_config(compose_config(["stage=sft", "model.tiny_hidden=128", "model.tiny_base=random"]))
    shipped = json.loads((TINY_READER / "config.json").read_text())
    assert np.isclose(shipped["text_config"]["hidden_size"], cfg.model.tiny_hidden)
