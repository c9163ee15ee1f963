"""The model card (README.md) of the model dirs the recipe writes: what it says, where it is
written (inside the merged model's atomic staging), and that the dir still loads as before."""

from __future__ import annotations

import json
import re
from dataclasses import asdict

import pytest
import torch
import yaml
from engine_utils import build_tiny, config, fake_samples

from recipe.fire_vla import files
from recipe.fire_vla.engine.checkpoints import checkpoint
from recipe.fire_vla.engine.models.model_card import rl_card, sft_card

ROWS = [
    {
        "update": 0,
        "reward_mean": 0.125,
        "valid_fraction": 0.5,
        "mean_l2": None,
        "routed_groups": 2,
        "psd_loss": 0.01,
        "grad_norm": 3.0,
        "lr": 1e-3,
        "prompt_ids": ["a"],
    },
    {
        "update": 1,
        "reward_mean": 0.25,
        "valid_fraction": 0.75,
        "mean_l2": 1.5,
        "routed_groups": 1,
        "psd_loss": 0.02,
        "grad_norm": 2.0,
        "lr": 1e-3,
        "prompt_ids": ["b"],
    },
]


def parts(card: str) -> tuple[dict, str, dict]:
    """(front matter, the markdown body, the run's config from the card's JSON block)."""
    _, front, body = card.split("---\n", 2)
    block = re.search(r"```json\n(.*?)\n```", body, re.S)
    return yaml.safe_load(front), body.lstrip("\n"), json.loads(block.group(1)) if block else {}


def test_a_fire_round_card_says_what_trained_it(tmp_path):
    cfg = config(["preset=smoke", f"run_dir={tmp_path}", "+round=1"])
    card = rl_card(
        cfg, tmp_path / "fire/round1/model", "fire/round1", "/ckpt/sft", "/ckpt/sft", 4, 2, ROWS, {"routed_groups": 3}
    )
    front, body, run_config = parts(card)
    assert front == {
        "library_name": "transformers",
        "pipeline_tag": "image-text-to-text",
        "tags": ["fire-vla", "psd", "grpo", "vision-language-action", "driving"],
    }
    assert body.splitlines()[0] == "# FIRE-VLA round 1 (`fire/round1`)"
    assert (
        "| algorithm | FIRE-VLA round 1 of 2: GRPO plus privileged self-distillation (PSD) on the routed groups "
        "(route `unresolved`, quantile 0.3, min valid 0.5; PSD lambda 0.1, top-16" in body
    )
    assert "| start | `/ckpt/sft` |" in body and "| teacher | `/ckpt/sft` (frozen) |" in body
    assert (
        f"| data | task `driving` (reward `trajectory`), `synthetic` records at `{tmp_path / 'data'}`, 4 prompts |"
        in body
    )
    assert "| updates | 2 x 2 prompts x G=2 = 8 rollouts; 3 groups routed to PSD in all |" in body
    assert "lr 0.001 (constant after 1 warm-up)" in body
    # the first and the last update's numbers; a null stays n/a, lists are left out
    assert "| update | reward_mean | valid_fraction | mean_l2 | routed_groups | psd_loss | grad_norm | lr |" in body
    assert "| 0 | 0.125 | 0.5 | n/a | 2 | 0.01 | 3 | 0.001 |" in body
    assert "| 1 | 0.25 | 0.75 | 1.5 | 1 | 0.02 | 2 | 0.001 |" in body
    assert f'AutoModelForImageTextToText.from_pretrained("{tmp_path / "fire/round1/model"}"' in body
    assert run_config == json.loads(json.dumps(asdict(cfg)))


def test_grpo_and_sft_cards(tmp_path):
    cfg = config(["preset=smoke", f"run_dir={tmp_path}", "algorithm=grpo"])
    front, body, _ = parts(rl_card(cfg, tmp_path / "m", "grpo", "/ckpt/sft", None, 8, 2, ROWS[:1], {}))
    assert front["tags"] == ["fire-vla", "grpo", "vision-language-action", "driving"]
    assert "| algorithm | standard GRPO, one continuous run |" in body and "| teacher |" not in body
    assert "| 0 | 0.125 |" in body and "| 1 |" not in body  # one update: one row
    cfg = config(["preset=smoke", f"run_dir={tmp_path}", "stage=sft"])
    sft_rows = [{"step": k, "loss": 2.0 - k, "grad_norm": 1.0, "lr": 1e-3} for k in range(3)]
    front, body, run_config = parts(
        sft_card(
            cfg, tmp_path / "sft/model", "/base", 6, 3, sft_rows, {"n": 2, "valid_fraction": 0.5, "reward_mean": 0.0625}
        )
    )
    assert front["tags"] == ["fire-vla", "sft", "vision-language-action", "driving"]
    assert body.splitlines()[0] == "# FIRE-VLA common SFT checkpoint"
    assert "| start | `/base` |" in body and "6 samples of split `sft_train`" in body
    assert "| steps | 3 x batch 8 |" in body
    assert "| held-out check | 2 calibration prompts at T=0.8: valid 0.500, reward 0.0625 |" in body
    assert (
        "| step | loss | grad_norm | lr |" in body
        and "| 0 | 2 | 1 | 0.001 |" in body
        and "| 2 | 0 | 1 | 0.001 |" in body
    )
    assert run_config["stage"] == "sft"


def test_the_card_is_written_with_the_weights_and_the_dir_still_loads(tmp_path, monkeypatch):
    from transformers import AutoConfig, AutoModelForImageTextToText

    from recipe.fire_vla.engine.models.model import check_model_dir, load_model_and_processor

    base = build_tiny(tmp_path / "base", fake_samples(4))
    front, body, _ = parts((tmp_path / "base" / "README.md").read_text())
    assert front["tags"] == ["fire-vla", "random-init", "tiny"] and "Not trained" in body
    model, processor = load_model_and_processor(base, dtype=torch.float32)
    out = checkpoint.save_merged_hf(model, tmp_path / "model", processor=processor, card="# card\n")
    assert (out / "README.md").read_text() == "# card\n"
    check_model_dir(out)
    assert AutoConfig.from_pretrained(out, local_files_only=True).model_type == "qwen2_5_vl"
    AutoModelForImageTextToText.from_pretrained(out, local_files_only=True)

    # a save that fails once the card is written, at the rename that publishes the staging dir,
    # leaves no card and no dir: the staging dir goes with it
    def fail(staging, final):
        assert (staging / "README.md").read_text() == "# card\n"
        raise OSError("no space left on device")

    monkeypatch.setattr(files, "publish_dir", fail)
    with pytest.raises(OSError, match="no space left"):
        checkpoint.save_merged_hf(model, tmp_path / "killed", processor=processor, card="# card\n")
    assert not list(tmp_path.glob("killed*"))
