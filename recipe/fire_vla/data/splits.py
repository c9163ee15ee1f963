"""Scene-disjoint splits as the paper describes them, written as a JSON manifest.

* ``evaluation``: whole scenes (paper: 150 held-out nuScenes scenes, i.e. the official val list),
  disjoint from every other split; all their samples, in record order.
* ``calibration``: the frozen-detector calibration split (Sec. 3.2, App. C: 256 samples from 37
  scenes, no sample or scene overlap with evaluation). Its scenes are also held out of SFT and RL:
  the paper calls it a *validation* split, and calibrating on memorised training samples would
  bias the SFT reward percentiles upwards. Samples are drawn round-robin over its shuffled scenes,
  so every calibration scene contributes.
* ``sft_train``: all samples of the remaining scenes.
* ``rl_prompts``: App. B "Round schedule": ``np.random.default_rng(seed).choice(pool, 1200,
  replace=False)`` with seed 42 over the RL pool (record order), then split *by position* into
  ``num_rounds`` disjoint subsets of 600 (:func:`round_prompts`). By default the RL pool is the SFT
  training samples (SFT and RL share scenes): the paper requires only that RL and SFT scenes are
  disjoint from evaluation, and the pool then is every sample not held out. ``rl_scenes=n`` holds
  ``n`` further scenes out for RL only, when RL prompts must be new to the SFT model.

Other random choices use independent streams ``default_rng([seed, k])`` so that changing, e.g., the
calibration size never changes the RL draw. Samples the loader dropped (fewer than 6 future key
frames) are counted in ``source_report``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import DataConfig
from ..files import atomic_write_text

SPLIT_NAMES = ("sft_train", "rl_prompts", "calibration", "evaluation")


class SplitError(ValueError):
    """Splits overlap, or sizes do not fit the data."""


@dataclass
class SplitManifest:
    seed: int
    sizes: dict
    splits: dict  # name -> {"scenes": sorted scene ids, "samples": ordered sample ids}
    sample_scene: dict  # sample id -> scene id, for every sample in a split
    rl_shares_sft_scenes: bool = True
    source_report: dict = field(default_factory=dict)

    def samples(self, name: str) -> list[str]:
        return list(self.splits[name]["samples"])

    def scenes(self, name: str) -> list[str]:
        return list(self.splits[name]["scenes"])

    def summary(self) -> dict:
        out = {name: {"scenes": len(s["scenes"]), "samples": len(s["samples"])} for name, s in self.splits.items()}
        out["rounds"] = [
            len(round_prompts(self, k, self.sizes["num_rounds"])) for k in range(1, self.sizes["num_rounds"] + 1)
        ]
        out["rl_shares_sft_scenes"] = self.rl_shares_sft_scenes
        out["source_report"] = self.source_report
        return out

    def to_dict(self) -> dict:
        data = {
            "seed": self.seed,
            "sizes": self.sizes,
            "rl_shares_sft_scenes": self.rl_shares_sft_scenes,
            "source_report": self.source_report,
            "splits": self.splits,
            "rounds": [
                round_prompts(self, k, self.sizes["num_rounds"]) for k in range(1, self.sizes["num_rounds"] + 1)
            ],
            "sample_scene": self.sample_scene,
        }
        return data

    def save(self, path: str) -> None:
        check_splits(self)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str) -> SplitManifest:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
        manifest = cls(
            seed=data["seed"],
            sizes=data["sizes"],
            splits=data["splits"],
            sample_scene=data["sample_scene"],
            rl_shares_sft_scenes=data["rl_shares_sft_scenes"],
            source_report=data.get("source_report", {}),
        )
        check_splits(manifest)
        return manifest


def split_sizes(data: DataConfig, num_rounds: int) -> dict:
    """:func:`make_splits`' size arguments from a run's ``data`` config section and ``rounds``."""
    return {
        "eval_scenes": data.eval_scenes,
        "calib_scenes": data.calib_scenes,
        "calib_samples": data.calib_samples,
        "rl_prompts": data.rl_prompts,
        "num_rounds": num_rounds,
    }


def _ids(record: Any) -> tuple[str, str]:
    if isinstance(record, (tuple, list)):
        return str(record[0]), str(record[1])
    return record.sample_id, record.scene_id


def _pick_scenes(candidates: Sequence[str], count: int, rng: np.random.Generator, what: str) -> list[str]:
    if count > len(candidates):
        raise SplitError(f"make_splits: {what} needs {count} scenes, only {len(candidates)} available")
    return sorted(rng.choice(np.asarray(candidates, dtype=object), count, replace=False).tolist()) if count else []


def _round_robin(by_scene: dict, scenes: Sequence[str], count: int, rng: np.random.Generator) -> list[str]:
    """``count`` samples taken one per scene in turn from the scenes' shuffled samples."""
    queues = [list(rng.permutation(np.asarray(by_scene[s], dtype=object))) for s in scenes]
    available = sum(len(q) for q in queues)
    if count > available:
        raise SplitError(f"make_splits: calibration needs {count} samples, its scenes have {available}")
    picked: list[str] = []
    while len(picked) < count:
        for queue in queues:
            if queue and len(picked) < count:
                picked.append(str(queue.pop(0)))
    return picked


def _index_records(records: Iterable[Any]) -> tuple[dict[str, list[str]], list[str], dict[str, str]]:
    """``(sample ids by scene, sample ids in record order, scene id by sample id)``; a repeated sample id
    is an error."""
    by_scene: dict[str, list[str]] = {}
    order: list[str] = []
    sample_scene: dict[str, str] = {}
    for record in records:
        sample_id, scene_id = _ids(record)
        if sample_id in sample_scene:
            raise SplitError(f"make_splits: duplicate sample id {sample_id!r}")
        sample_scene[sample_id] = scene_id
        by_scene.setdefault(scene_id, []).append(sample_id)
        order.append(sample_id)
    return by_scene, order, sample_scene


def _evaluation_scenes(
    eval_scenes: int | Sequence[str], all_scenes: list[str], by_scene: dict, seed: int, source_report: dict | None
) -> tuple[list[str], dict | None]:
    """``(evaluation scenes, source_report)``: ``eval_scenes`` scenes drawn from all of them, or the given
    scene ids that the records hold (``source_report`` then counts the ones they do not)."""
    if isinstance(eval_scenes, int):
        return _pick_scenes(all_scenes, eval_scenes, np.random.default_rng([seed, 0]), "evaluation"), source_report
    evaluation = sorted(set(eval_scenes) & set(by_scene))
    missing = sorted(set(eval_scenes) - set(by_scene))
    if missing and not evaluation:
        raise SplitError(f"make_splits: none of the evaluation scenes are in the records (e.g. {missing[:3]})")
    # e.g. v1.0-mini holds 2 of the 150 official val scenes: keep the ones present, say so.
    return evaluation, {**(source_report or {}), "eval_scenes_not_in_records": len(missing)}


def _training_pool(
    all_scenes: list[str], by_scene: dict, evaluation: list[str], train_scenes: Sequence[str] | None
) -> list[str]:
    """The scenes the calibration, SFT and RL splits draw from: ``train_scenes`` that the records hold
    (none may be an evaluation scene), by default every scene outside ``evaluation``."""
    held = set(evaluation)
    if train_scenes is None:
        return [s for s in all_scenes if s not in held]
    overlap = sorted(set(train_scenes) & held)
    if overlap:
        raise SplitError(f"make_splits: train scenes overlap evaluation scenes: {overlap[:5]}")
    return sorted(set(train_scenes) & set(by_scene))


def _in_order(scenes: Sequence[str], order: list[str], sample_scene: dict[str, str]) -> list[str]:
    """The samples of ``scenes``, in record order."""
    wanted = set(scenes)
    return [sid for sid in order if sample_scene[sid] in wanted]


def _draw_rl_prompts(rl_pool: list[str], rl_prompts: int, seed: int) -> list[str]:
    if rl_prompts > len(rl_pool):
        raise SplitError(f"make_splits: {rl_prompts} RL prompts requested, the RL pool has {len(rl_pool)} samples")
    # App. B: the frozen prompt set, sampled without replacement with the split seed (42).
    return np.random.default_rng(seed).choice(np.asarray(rl_pool, dtype=object), rl_prompts, replace=False).tolist()


def make_splits(
    records: Iterable[Any],
    *,
    eval_scenes: int | Sequence[str],
    calib_scenes: int,
    calib_samples: int,
    rl_prompts: int,
    num_rounds: int,
    train_scenes: Sequence[str] | None = None,
    rl_scenes: int | None = None,
    seed: int,
    source_report: dict | None = None,
) -> SplitManifest:
    """Build the four splits (module doc). ``records`` are samples (``.sample_id``, ``.scene_id``)
    or ``(sample_id, scene_id)`` pairs. The sizes and the seed come from the run's ``data`` section
    (:func:`split_sizes`, ``data.split_seed``: the one home of the paper's sizes is config.DataConfig).
    ``eval_scenes``: a count drawn from all scenes, or explicit
    scene ids (nuScenes: the official val list). ``train_scenes``: restrict the non-evaluation
    splits to these scenes (nuScenes: the official train list); default: every other scene."""
    by_scene, order, sample_scene = _index_records(records)
    all_scenes = sorted(by_scene)
    if rl_prompts % num_rounds:
        raise SplitError(f"make_splits: {rl_prompts} RL prompts do not split into {num_rounds} equal rounds")

    evaluation, source_report = _evaluation_scenes(eval_scenes, all_scenes, by_scene, seed, source_report)
    pool = _training_pool(all_scenes, by_scene, evaluation, train_scenes)

    calibration = _pick_scenes(pool, calib_scenes, np.random.default_rng([seed, 1]), "calibration")
    calib_ids = _round_robin(by_scene, calibration, calib_samples, np.random.default_rng([seed, 2]))
    rest = [s for s in pool if s not in set(calibration)]
    rl_only = _pick_scenes(rest, rl_scenes, np.random.default_rng([seed, 3]), "RL") if rl_scenes else []
    sft = [s for s in rest if s not in set(rl_only)]

    sft_ids = _in_order(sft, order, sample_scene)
    rl_pool = _in_order(rl_only, order, sample_scene) if rl_scenes else sft_ids
    rl_ids = _draw_rl_prompts(rl_pool, rl_prompts, seed)
    splits = {
        "sft_train": {"scenes": sft, "samples": sft_ids},
        "rl_prompts": {"scenes": sorted({sample_scene[s] for s in rl_ids}), "samples": rl_ids},
        "calibration": {"scenes": calibration, "samples": calib_ids},
        "evaluation": {"scenes": evaluation, "samples": _in_order(evaluation, order, sample_scene)},
    }
    used = {sid for split in splits.values() for sid in split["samples"]}
    sizes = {
        "eval_scenes": len(evaluation),
        "calib_scenes": calib_scenes,
        "calib_samples": calib_samples,
        "rl_prompts": rl_prompts,
        "num_rounds": num_rounds,
        "rl_scenes": rl_scenes or 0,
    }
    manifest = SplitManifest(
        seed=seed,
        sizes=sizes,
        splits=splits,
        sample_scene={sid: sample_scene[sid] for sid in order if sid in used},
        rl_shares_sft_scenes=not rl_scenes,
        source_report=dict(source_report or {}),
    )
    check_splits(manifest)
    return manifest


def round_prompts(manifest: SplitManifest, round_index: int, num_rounds: int = 2) -> list[str]:
    """The RL prompt ids of round ``round_index`` (1-based, as ``+round=1``): the frozen prompt list
    split by position into ``num_rounds`` equal parts (``num_rounds=1``: the whole set, as GRPO
    uses it). The trainer shuffles within the round with its own seeded sampler."""
    prompts = manifest.splits["rl_prompts"]["samples"]
    if num_rounds < 1 or len(prompts) % num_rounds:
        raise SplitError(f"round_prompts: {len(prompts)} prompts do not split into {num_rounds} equal rounds")
    if not 1 <= round_index <= num_rounds:
        raise SplitError(f"round_prompts: round_index must be in 1..{num_rounds}, got {round_index}")
    size = len(prompts) // num_rounds
    return list(prompts[(round_index - 1) * size : round_index * size])


def check_splits(manifest: SplitManifest) -> None:
    """Raise :class:`SplitError` naming the first violation: duplicate samples (so the position-split
    rounds are disjoint too), a sample outside its split's scenes, evaluation scenes or samples
    shared with another split, calibration shared with SFT/RL, RL scenes shared with SFT when
    ``rl_shares_sft_scenes`` is False, or sizes that differ from ``manifest.sizes``."""
    splits, scene_of = manifest.splits, manifest.sample_scene
    missing = [n for n in SPLIT_NAMES if n not in splits]
    if missing:
        raise SplitError(f"check_splits: manifest lacks splits {missing}")
    for name in SPLIT_NAMES:
        samples, scenes = splits[name]["samples"], set(splits[name]["scenes"])
        if len(set(samples)) != len(samples):
            raise SplitError(f"check_splits: split {name!r} lists a sample twice")
        for sid in samples:
            if scene_of.get(sid) not in scenes:
                raise SplitError(f"check_splits: sample {sid!r} of split {name!r} is not in its scenes")
    scenes = {n: set(splits[n]["scenes"]) for n in SPLIT_NAMES}
    samples = {n: set(splits[n]["samples"]) for n in SPLIT_NAMES}
    pairs = [
        ("evaluation", "sft_train"),
        ("evaluation", "rl_prompts"),
        ("evaluation", "calibration"),
        ("calibration", "sft_train"),
        ("calibration", "rl_prompts"),
    ]
    if not manifest.rl_shares_sft_scenes:
        pairs.append(("rl_prompts", "sft_train"))
    for a, b in pairs:
        shared = sorted(scenes[a] & scenes[b])
        if shared:
            raise SplitError(f"check_splits: splits {a!r} and {b!r} share scenes {shared[:5]}")
        shared = sorted(samples[a] & samples[b])
        if shared:
            raise SplitError(f"check_splits: splits {a!r} and {b!r} share samples {shared[:5]}")
    sizes = manifest.sizes
    expected = {"rl_prompts": sizes["rl_prompts"], "calibration": sizes["calib_samples"]}
    for name, count in expected.items():
        if len(splits[name]["samples"]) != count:
            raise SplitError(
                f"check_splits: split {name!r} has {len(splits[name]['samples'])} samples, expected {count}"
            )
    if len(scenes["calibration"]) != sizes["calib_scenes"]:
        raise SplitError(
            f"check_splits: calibration has {len(scenes['calibration'])} scenes, expected {sizes['calib_scenes']}"
        )
    if sizes["rl_prompts"] % sizes["num_rounds"]:
        raise SplitError(
            f"check_splits: {sizes['rl_prompts']} RL prompts do not split into {sizes['num_rounds']} equal rounds"
        )
