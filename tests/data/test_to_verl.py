"""``python -m recipe.fire_vla.data.to_verl``: the project's records as verl's RL parquet, read
back with verl's own ``RLHFDataset`` (docs/verl.md, Data)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")

from omegaconf import OmegaConf  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    from recipe.fire_vla.data import synthetic

    tmp = tmp_path_factory.mktemp("to_verl")
    synthetic.main(
        [
            f"data.root={tmp / 'data'}",
            "data.num_scenes=6",
            "data.samples_per_scene=4",
            "data.eval_scenes=1",
            "data.calib_scenes=1",
            "data.calib_samples=2",
            "data.rl_prompts=4",
            "trainer.seed=0",
        ]
    )
    out = subprocess.run(
        [sys.executable, "-m", "recipe.fire_vla.data.to_verl", "--data", str(tmp / "data"), "--out", str(tmp / "verl")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return tmp, json.loads(out.stdout.strip().splitlines()[-1])


def test_converter_writes_train_and_val_that_verls_dataset_reads(converted):
    from verl.utils.dataset.rl_dataset import RLHFDataset

    from fire_plugin.reward import as_waypoints
    from recipe.fire_vla.data.prompts import student_context
    from recipe.fire_vla.data.records import load_records
    from recipe.fire_vla.data.splits import SplitManifest, round_prompts
    from recipe.fire_vla.engine.models.model import CHAT_TEMPLATE, ImageOnlyQwen2_5_VLProcessor
    from recipe.fire_vla.engine.models.tiny_model import build_image_processor, build_tokenizer

    tmp, counts = converted
    records = {s.sample_id: s for s in load_records(str(tmp / "data/records.jsonl"))}
    manifest = SplitManifest.load(str(tmp / "data/splits.json"))
    expected = {"train": round_prompts(manifest, 1, 2), "val": manifest.samples("evaluation")}
    assert counts == {"out": str(tmp / "verl"), "train": 2, "val": 4}
    tok = build_tokenizer(["x"], vocab_size=300)
    processor = ImageOnlyQwen2_5_VLProcessor(
        image_processor=build_image_processor(), tokenizer=tok, chat_template=CHAT_TEMPLATE
    )
    # filter_overlong_prompts off: verl measures image prompts with qwen_vl_utils (needs torchvision)
    cfg = OmegaConf.create(
        {
            "image_key": "images",
            "prompt_key": "prompt",
            "max_prompt_length": 4096,
            "filter_overlong_prompts": False,
            "cache_dir": str(tmp / "cache"),
        }
    )
    for split, ids in expected.items():
        dataset = RLHFDataset(str(tmp / "verl" / f"{split}.parquet"), tok, cfg, processor=processor)
        assert len(dataset) == len(ids)
        for index, sample_id in enumerate(ids):
            row, sample = dataset[index], records[sample_id]
            assert row["extra_info"]["sample_id"] == sample_id and row["index"] == index
            assert row["extra_info"]["split"] == split and row["data_source"] == "fire_vla"
            np.testing.assert_array_equal(as_waypoints(row["reward_model"]["ground_truth"]), sample.future)
            # verl's messages are the project's student messages, the image decoded from the bytes
            (message,) = row["raw_prompt"]
            image_part, text_part = message["content"]
            want = student_context(sample)[0]["content"]
            assert text_part == want[1] and image_part["type"] == "image"
            with Image.open(sample.image) as original:
                assert np.array_equal(
                    np.asarray(image_part["image"].convert("RGB")), np.asarray(original.convert("RGB"))
                )
            render = lambda messages: processor.apply_chat_template(  # noqa: E731
                messages, add_generation_prompt=True, tokenize=False
            )
            assert render(row["raw_prompt"]) == render(student_context(sample))


def test_converter_names_what_is_missing(tmp_path):
    from recipe.fire_vla.data import to_verl

    with pytest.raises(FileNotFoundError, match="records.jsonl"):
        to_verl.convert(tmp_path, tmp_path / "out")


def test_converter_rejects_a_round_the_manifest_lacks(converted):
    from recipe.fire_vla.data import to_verl

    tmp, _ = converted
    with pytest.raises(ValueError, match="--round 3 .* 1..2"):
        to_verl.convert(tmp / "data", tmp / "other", round_index=3)
    assert not (tmp / "other" / "train.parquet").exists()


def test_verls_own_loaders_read_a_project_model_dir_as_vision_language(converted):
    """verl's hf_tokenizer/hf_processor on a directory the project wrote (the tiny factory's
    layout, also SFT's and every job's merged model): a Qwen2_5_VLProcessor, so RLHFDataset takes
    the vision path (qwen_vl_utils, overlong filter on) and yields the image with its pixels."""
    pytest.importorskip("qwen_vl_utils", reason="verl's vision path needs qwen_vl_utils (the verl extra)")
    from transformers import Qwen2_5_VLProcessor
    from verl.utils import hf_processor, hf_tokenizer
    from verl.utils.dataset.rl_dataset import RLHFDataset

    from recipe.fire_vla.engine.models.tiny_model import build_tiny_model

    tmp, _ = converted
    path = build_tiny_model(tmp / "model", ["speed 4.20 m/s. Plan six waypoints."] * 4, vocab_size=400)
    tokenizer, processor = hf_tokenizer(str(path)), hf_processor(str(path))
    assert type(processor) is Qwen2_5_VLProcessor
    cfg = OmegaConf.create(
        {
            "image_key": "images",
            "prompt_key": "prompt",
            "max_prompt_length": 4096,
            "filter_overlong_prompts": True,
            "cache_dir": str(tmp / "cache_vl"),
        }
    )
    dataset = RLHFDataset(str(tmp / "verl" / "train.parquet"), tokenizer, cfg, processor=processor)
    assert len(dataset) == 2  # nothing filtered: the prompts fit
    row = dataset[0]
    (message,) = row["raw_prompt"]
    image = message["content"][0]["image"]
    inputs = processor(
        text=[processor.apply_chat_template(row["raw_prompt"], add_generation_prompt=True, tokenize=False)],
        images=[image],
        return_tensors="pt",
    )
    assert inputs["pixel_values"].shape[0] == int(inputs["image_grid_thw"].prod())
    assert (
        int((inputs["input_ids"] == processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")).sum())
        == int(inputs["image_grid_thw"].prod()) // 4
    )  # 2x2 merge: one token per 4 patches
