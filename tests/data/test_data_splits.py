"""Splits: paper-scale sizes, seed-42 prompt draw, round schedule, disjointness and its checks."""

from collections import Counter

import numpy as np
import pytest

from recipe.fire_vla.data.splits import SplitError, SplitManifest, check_splits, make_splits, round_prompts

# A fake pool: 120 scenes x 25 samples = 3000 ids, in record order scene by scene.
POOL = [(f"sc{s:03d}-{k:02d}", f"sc{s:03d}") for s in range(120) for k in range(25)]
PAPER = {"eval_scenes": 20, "calib_scenes": 37, "calib_samples": 256, "rl_prompts": 1200, "num_rounds": 2}


@pytest.fixture(scope="module")
def paper():
    return make_splits(POOL, **PAPER, seed=42)


def test_sizes_and_disjointness(paper):
    # 20 eval scenes (500 samples), 37 calibration scenes, 120 - 57 = 63 SFT scenes (1575 samples).
    assert len(paper.scenes("evaluation")) == 20 and len(paper.samples("evaluation")) == 500
    assert len(paper.scenes("calibration")) == 37 and len(paper.samples("calibration")) == 256
    assert len(paper.scenes("sft_train")) == 63 and len(paper.samples("sft_train")) == 1575
    assert len(paper.samples("rl_prompts")) == 1200 and len(set(paper.samples("rl_prompts"))) == 1200
    scenes = {name: set(paper.scenes(name)) for name in paper.splits}
    assert not scenes["evaluation"] & (scenes["sft_train"] | scenes["calibration"] | scenes["rl_prompts"])
    assert not scenes["calibration"] & (scenes["sft_train"] | scenes["rl_prompts"])
    assert scenes["rl_prompts"] <= scenes["sft_train"] and paper.rl_shares_sft_scenes
    assert set(paper.samples("rl_prompts")) <= set(paper.samples("sft_train"))


def test_calibration_uses_every_one_of_its_scenes(paper):
    # Round robin: 256 = 37 * 6 + 34, so 34 scenes give 7 samples and 3 give 6.
    per_scene = Counter(paper.sample_scene[s] for s in paper.samples("calibration"))
    assert sorted(Counter(per_scene.values()).items()) == [(6, 3), (7, 34)]


def test_rl_prompts_are_the_seed_42_draw_split_by_position(paper):
    # App. B: 1,200 prompts without replacement with seed 42 from the RL pool (SFT samples, record order).
    pool = np.asarray(paper.samples("sft_train"), dtype=object)
    assert paper.samples("rl_prompts") == np.random.default_rng(42).choice(pool, 1200, replace=False).tolist()
    first, second = round_prompts(paper, 1), round_prompts(paper, 2)
    assert len(first) == len(second) == 600 and not set(first) & set(second)
    assert first + second == paper.samples("rl_prompts")
    assert round_prompts(paper, 1, num_rounds=1) == paper.samples("rl_prompts")  # GRPO's whole set
    again = make_splits(POOL, **PAPER, seed=42)
    assert again.to_dict() == paper.to_dict()
    other = make_splits(POOL, **PAPER, seed=43)
    assert other.samples("rl_prompts") != paper.samples("rl_prompts")


def test_rl_draw_does_not_depend_on_calibration_size():
    # Independent streams: a different calibration size keeps the eval/calibration scenes and the
    # RL draw's seed; only calibration membership changes.
    a = make_splits(POOL, **{**PAPER, "calib_samples": 256}, seed=42)
    b = make_splits(POOL, **{**PAPER, "calib_samples": 100}, seed=42)
    assert a.scenes("calibration") == b.scenes("calibration")
    assert a.samples("rl_prompts") == b.samples("rl_prompts")


def test_round_prompts_rejects_bad_rounds(paper):
    for bad in (0, 3):
        with pytest.raises(SplitError, match="round_index must be in 1..2"):
            round_prompts(paper, bad)
    with pytest.raises(SplitError, match="do not split into 7 equal rounds"):
        round_prompts(paper, 1, num_rounds=7)


def test_demo_scale_same_structure():
    pool = [(f"d{s:02d}-{k}", f"d{s:02d}") for s in range(48) for k in range(8)]
    demo = make_splits(pool, eval_scenes=8, calib_scenes=4, calib_samples=32, rl_prompts=48, num_rounds=2, seed=42)
    assert [len(round_prompts(demo, k)) for k in (1, 2)] == [24, 24]
    assert len(demo.samples("calibration")) == 32 and len(demo.scenes("sft_train")) == 36


def test_explicit_scene_lists_and_rl_only_scenes():
    val = [f"sc{s:03d}" for s in range(100, 120)]
    train = [f"sc{s:03d}" for s in range(0, 90)]  # scenes 90..99 are in neither list: unused
    manifest = make_splits(
        POOL,
        eval_scenes=val,
        train_scenes=train,
        calib_scenes=10,
        calib_samples=50,
        rl_prompts=100,
        num_rounds=2,
        rl_scenes=20,
        seed=42,
    )
    assert manifest.scenes("evaluation") == val
    used = set().union(*(manifest.scenes(n) for n in ("sft_train", "calibration", "rl_prompts")))
    assert used <= set(train)
    assert len(manifest.scenes("sft_train")) == 60 and not manifest.rl_shares_sft_scenes
    assert not set(manifest.scenes("rl_prompts")) & set(manifest.scenes("sft_train"))
    with pytest.raises(SplitError, match="train scenes overlap evaluation scenes"):
        make_splits(POOL, train_scenes=val[:1] + train, **{**PAPER, "eval_scenes": val}, seed=42)


def test_save_load_round_trip(paper, tmp_path):
    path = tmp_path / "splits.json"
    paper.save(str(path))
    loaded = SplitManifest.load(str(path))
    assert loaded.to_dict() == paper.to_dict()
    assert loaded.summary()["rounds"] == [600, 600]


def _tampered(manifest, name, add):
    data = manifest.to_dict()
    splits = {k: {"scenes": list(v["scenes"]), "samples": list(v["samples"])} for k, v in data["splits"].items()}
    sample_scene = dict(data["sample_scene"])
    for sample_id, scene_id in add:
        splits[name]["samples"].append(sample_id)
        splits[name]["scenes"] = sorted(set(splits[name]["scenes"]) | {scene_id})
        sample_scene[sample_id] = scene_id
    return SplitManifest(
        seed=42,
        sizes=dict(data["sizes"]),
        splits=splits,
        sample_scene=sample_scene,
        rl_shares_sft_scenes=data["rl_shares_sft_scenes"],
    )


def test_check_splits_names_the_overlap(paper):
    eval_sample = paper.samples("evaluation")[0]
    with pytest.raises(SplitError, match="'evaluation' and 'sft_train' share scenes"):
        check_splits(_tampered(paper, "sft_train", [(eval_sample, paper.sample_scene[eval_sample])]))
    calib_scene = paper.scenes("calibration")[0]
    with pytest.raises(SplitError, match="'calibration' and 'sft_train' share scenes"):
        check_splits(_tampered(paper, "sft_train", [("new-id", calib_scene)]))
    with pytest.raises(SplitError, match="lists a sample twice"):
        first = paper.samples("rl_prompts")[0]
        check_splits(_tampered(paper, "rl_prompts", [(first, paper.sample_scene[first])]))
    bad = _tampered(paper, "rl_prompts", [])
    bad.sample_scene[bad.samples("rl_prompts")[0]] = "elsewhere"
    with pytest.raises(SplitError, match="is not in its scenes"):
        check_splits(bad)
    short = _tampered(paper, "calibration", [])
    short.splits["calibration"]["samples"].pop()
    with pytest.raises(SplitError, match="'calibration' has 255 samples, expected 256"):
        check_splits(short)


def test_sizes_that_do_not_fit():
    with pytest.raises(SplitError, match="1200 RL prompts requested, the RL pool has 1075"):
        make_splits(POOL, **{**PAPER, "eval_scenes": 40}, seed=42)  # 120 - 40 - 37 = 43 scenes = 1075 samples
    with pytest.raises(SplitError, match="calibration needs 37 scenes, only 30 available"):
        make_splits(POOL, **{**PAPER, "eval_scenes": 90}, seed=42)
    with pytest.raises(SplitError, match="do not split into 2 equal rounds"):
        make_splits(POOL, **{**PAPER, "rl_prompts": 1201}, seed=42)
    with pytest.raises(SplitError, match="duplicate sample id"):
        make_splits(POOL + POOL[:1], **PAPER, seed=42)
