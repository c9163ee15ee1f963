"""Evaluation runner (paper Sec. 4 "Evaluation protocol"): per-sample JSONL for one checkpoint.

For every sample, in the given order, one low-temperature response (n=1, temperature 0.2) and
G stochastic responses (G=4, temperature 0.8) are generated in-process with the rollout's own
sampler (``engine.sequences.generate``: the G copies share one prompt forward).
Sampling seeds depend only on ``(seed, batch index, mode)`` (:func:`derive_seed`), so every
checkpoint evaluated with the same settings and ordered samples sees the same seeds.

One JSON line per sample::

    {"index", "sample_id", "scene_id", "gt": [[x, y, ...] x T],
     "single": CANDIDATE, "group": [CANDIDATE x G]}
    CANDIDATE = {"text", "finished", "num_tokens", "waypoints": [[x, y, ...] x T] | null,
                 "valid", "reward", "l2": [e_t x T], "avg_l2"}

The answer shape (T points of D coordinates) is the ground truth's; the reward is the task's
score function by name (``task.reward`` in ``fire_plugin.reward.REWARDS``, driving: Eq. 1).
Invalid candidates are kept: reward 0, ``waypoints`` null, and ``l2`` measured from the fallback
trajectory (docs/design.md, "Conventions": all-zero waypoints, the ego stays put). Next to
``<split>.jsonl`` the runner writes ``<split>.config.json`` (the exact settings) before
generating and ``<split>.summary.json`` after. Completed batches go to ``<split>.jsonl.partial``
(fsynced), so an interrupted run resumes at the next batch when its config is unchanged.

Reading the records back for the metrics: :mod:`.records`.

Command: ``python -m recipe.fire_vla stage=eval run_dir=RUN eval.name=sft eval.split=evaluation``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from fire_plugin.reward import REWARDS, compute_score
from fire_plugin.trajectory import parse_waypoints

from ..engine import schedule
from ..files import atomic_write_json, atomic_write_text, job_lock
from ..config import EvalConfig, JobConfig, RolloutConfig, load_run_config
from .records import read_jsonl, sidecar

MODES = ("single", "group")
EVAL_BATCH_SIZE = EvalConfig.batch_size
SCHEMA_VERSION = 1


# --- scoring ---------------------------------------------------------------------------------

def derive_seed(seed: int, batch_index: int, mode: str) -> int:
    """The generation seed of one batch: a function of ``(seed, batch index, mode)`` only."""
    if mode not in MODES:
        raise ValueError(f"derive_seed: mode must be one of {MODES}, got {mode!r}")
    # the training rule (engine.schedule.derive_seed): the batch is the step, the mode a parallel stream
    return schedule.derive_seed(int(seed), step=int(batch_index), rank=MODES.index(mode))


def score_candidate(text: str, gt: np.ndarray, fallback: np.ndarray, finished: bool = True,
                    num_tokens: int = 0, score_fn: Callable = compute_score) -> dict:
    """The JSONL candidate record of one response (see module docstring); ``score_fn`` is the
    task's reward (verl's ``compute_score`` signature), valid only when the answer also parses."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = parse_waypoints(text, num_points=gt.shape[0], dim=gt.shape[1])
    scored = score_fn("eval", text, gt.tolist())
    valid = pred is not None and bool(scored["valid"])
    used = pred if valid else fallback
    l2 = np.linalg.norm(used - gt, axis=-1)
    return {"text": text, "finished": bool(finished), "num_tokens": int(num_tokens),
            "waypoints": pred.tolist() if valid else None, "valid": valid,
            "reward": float(scored["score"]) if valid else 0.0, "l2": l2.tolist(), "avg_l2": float(l2.mean())}


def _fallback_array(fallback, shape) -> np.ndarray:
    if isinstance(fallback, str):
        if fallback != "zeros":
            raise ValueError(f"fallback: expected 'zeros' or a [T, D] list, got {fallback!r}")
        return np.zeros(shape)
    arr = np.asarray(fallback, dtype=np.float64)
    if arr.shape != tuple(shape) or not np.all(np.isfinite(arr)):
        raise ValueError(f"fallback: expected a finite {tuple(shape)} trajectory, got shape {arr.shape}")
    return arr


# --- the runner ------------------------------------------------------------------------------

def _sample_ids_digest(samples) -> str:
    return hashlib.sha256("\n".join(s.sample_id for s in samples).encode()).hexdigest()


def _resume_rows(partial: Path, samples, batch_size: int) -> list[str]:
    """Lines of whole completed batches in ``partial`` that match the expected samples."""
    if not partial.exists():
        return []
    lines = []
    for line in partial.read_text(encoding="utf-8").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            break  # a line cut by an interruption: redo its batch
        if len(lines) >= len(samples) or row.get("sample_id") != samples[len(lines)].sample_id:
            return []
        lines.append(line)
    keep = len(lines) if len(lines) == len(samples) else len(lines) // batch_size * batch_size
    return lines[:keep]


def _device(device):
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def evaluate_checkpoint(model_path, samples: Sequence, out_jsonl, *,
                        single_temperature: float = RolloutConfig.eval_single_temperature,
                        group_temperature: float = RolloutConfig.eval_group_temperature,
                        group_size: int = RolloutConfig.eval_group_size, max_new_tokens: int,
                        seed: int = 0, batch_size: int = EVAL_BATCH_SIZE, max_pixels: int | None = None,
                        min_pixels: int | None = None, config: dict | None = None, top_p: float = 1.0,
                        fallback="zeros", device=None, dtype=None, split: str = "",
                        prompt_builder: Callable | None = None, reward: str = "trajectory",
                        resume: bool = True, progress: bool = False) -> dict:
    """Generate and score single-sample and G-sample responses for ``samples``; write the JSONL.

    ``samples`` are task records (``future`` = ground truth) in the evaluation order;
    ``prompt_builder`` is the task's student context (default: driving's) and ``reward`` its
    score function's name in ``REWARDS``; ``batch_size`` samples share one generate call per mode (the group call
    holds ``batch_size * group_size`` responses). ``config`` (e.g. the resolved run config) is
    stored in the config sidecar. Returns the summary (also written as ``<split>.summary.json``).
    """
    import torch
    import transformers

    from ..data.prompts import student_context
    from ..engine.model import load_model_and_processor
    from fire_plugin.privileged import forbidden_content

    from ..engine.sequences import Sampling, generate, generation_settings, response_budget

    if not samples:
        raise ValueError("evaluate_checkpoint: no samples")
    if group_size < 1 or batch_size < 1 or max_new_tokens < 1:
        raise ValueError(f"evaluate_checkpoint: group_size, batch_size, max_new_tokens must be >= 1, "
                         f"got {group_size}, {batch_size}, {max_new_tokens}")
    build = prompt_builder or student_context
    score_fn = REWARDS.get(reward)
    gt_shape = np.asarray(samples[0].future).shape
    fill = _fallback_array(fallback, gt_shape)
    out = Path(out_jsonl)
    settings = {
        "schema_version": SCHEMA_VERSION, "model_path": os.path.abspath(os.fspath(model_path)),
        "split": split, "num_samples": len(samples), "sample_ids_sha256": _sample_ids_digest(samples),
        "seed": seed, "seed_rule": "seed + 100003 * batch_index + 7919 * mode (0=single, 1=group)",
        "batch_size": batch_size, "max_pixels": max_pixels, "min_pixels": min_pixels,
        "fallback": fallback if isinstance(fallback, str) else fill.tolist(),
        "prompt_builder": f"{build.__module__}.{build.__qualname__}", "reward": reward, "dtype": str(dtype),
        "config": config or {},
    }
    # a second evaluation writing this file fails at once, naming the first (files.job_lock)
    with job_lock(out, f"evaluation of {model_path}"):
        started = time.perf_counter()
        dev = _device(device)
        model, processor = load_model_and_processor(model_path, dtype=dtype, device=dev,
                                                    max_pixels=max_pixels, min_pixels=min_pixels)
        model.eval()
        # What generate() uses, all of it (the checkpoint's generation_config.json is never applied).
        single_sampling, group_sampling = (Sampling(t, top_p, max_new_tokens)
                                           for t in (single_temperature, group_temperature))
        settings["single"] = {"n": 1, **generation_settings(single_sampling, processor.tokenizer)}
        settings["group"] = {"n": group_size, **generation_settings(group_sampling, processor.tokenizer)}
        response_budget(processor.tokenizer, [s.future for s in samples], max_new_tokens, f"evaluation {out.name}")
        config_path, partial = sidecar(out, "config"), out.with_name(out.name + ".partial")
        same_run = config_path.exists() and json.loads(config_path.read_text()).get("settings") == settings
        done = _resume_rows(partial, samples, batch_size) if resume and same_run else []
        atomic_write_json(config_path, {"settings": settings, "versions": {
            "torch": torch.__version__, "transformers": transformers.__version__}})
        atomic_write_text(partial, "".join(line + "\n" for line in done))
        n_batches = -(-len(samples) // batch_size)
        batches = range(n_batches if len(done) == len(samples) else len(done) // batch_size, n_batches)
        with torch.no_grad(), open(partial, "a", encoding="utf-8") as fh:
            for b in tqdm(batches, desc=f"eval {out.parent.name}/{out.stem}", disable=not progress, dynamic_ncols=True):
                batch = samples[b * batch_size:(b + 1) * batch_size]
                messages = [build(s) for s in batch]
                banned = [forbidden_content(s.future) for s in batch]
                single = generate(model, processor, messages, Sampling(
                    single_temperature, top_p, max_new_tokens, derive_seed(seed, b, "single")), forbidden=banned)
                group = generate(model, processor, [m for m in messages for _ in range(group_size)], Sampling(
                    group_temperature, top_p, max_new_tokens, derive_seed(seed, b, "group")),
                    forbidden=[f for f in banned for _ in range(group_size)])
                lines = []
                for i, sample in enumerate(batch):
                    gt = np.asarray(sample.future, dtype=np.float64)
                    cands = [score_candidate(r.text, gt, fill, r.finished, len(r.token_ids), score_fn)
                             for r in [single[i], *group[i * group_size:(i + 1) * group_size]]]
                    lines.append(json.dumps({"index": b * batch_size + i, "sample_id": sample.sample_id,
                                             "scene_id": sample.scene_id, "gt": gt.tolist(),
                                             "single": cands[0], "group": cands[1:]}))
                fh.write("".join(line + "\n" for line in lines))
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(partial, out)
        summary = summarize(read_jsonl(out))
        summary.update(seconds=round(time.perf_counter() - started, 3), resumed_samples=len(done),
                       jsonl=str(out), config=str(config_path), device=str(dev))
        atomic_write_json(sidecar(out, "summary"), summary)
        return summary


def summarize(rows: Sequence[dict]) -> dict:
    """Headline numbers of a JSONL: means, invalid counts (every candidate counted)."""
    single = [r["single"] for r in rows]
    group = [c for r in rows for c in r["group"]]
    return {"samples": len(rows),
            "single": {"reward": float(np.mean([c["reward"] for c in single])),
                       "avg_l2": float(np.mean([c["avg_l2"] for c in single])),
                       "invalid": sum(not c["valid"] for c in single), "candidates": len(single)},
            "group": {"reward": float(np.mean([np.mean([c["reward"] for c in r["group"]]) for r in rows])),
                      "avg_l2": float(np.mean([np.mean([c["avg_l2"] for c in r["group"]]) for r in rows])),
                      "invalid": sum(not c["valid"] for c in group), "candidates": len(group)}}


# --- the stage -------------------------------------------------------------------------------------

def default_model(run_dir: Path, name: str) -> Path:
    """The checkpoint a method name refers to in the run layout (fire = the last round)."""
    if name == "fire":
        rounds = sorted((run_dir / "fire").glob("round*/model"), key=lambda p: int(p.parent.name[5:] or 0))
        if not rounds:
            raise FileNotFoundError(f"no FIRE-VLA round model under {run_dir / 'fire'}; pass eval.model=DIR")
        return rounds[-1]
    return run_dir / name / "model"


def dataset_of(cfg: JobConfig) -> tuple[Path, str]:
    """``(dataset dir, image root)`` of a run's config: ``data.root`` / ``data.image_root`` (a
    nuScenes run keeps its records outside the run dir and its images under the dataroot; a
    relative ``data.root`` is relative to the working directory, as in training), else
    ``RUN/data`` with images relative to the dataset dir."""
    root = Path(cfg.data.root or Path(cfg.run_dir) / "data")
    return root, str(cfg.data.image_root or root)


def run_dataset(run_dir, data_dir=None, image_root=None) -> tuple[Path, str]:
    """:func:`dataset_of` the run's saved config (:func:`config.load_run_config`); each given
    argument wins on its own."""
    cfg = load_run_config(run_dir)
    data = replace(cfg.data, root=str(data_dir or cfg.data.root), image_root=str(image_root or cfg.data.image_root))
    return dataset_of(replace(cfg, run_dir=str(run_dir), data=data))


def run_eval(cfg: JobConfig, given: frozenset = frozenset()) -> dict:
    """``stage=eval``: one checkpoint (``eval.model``, else the run layout's for ``eval.name``) on
    ``eval.split`` of the run's dataset, sampled with the run's ``rollout.eval_*`` settings.
    ``cfg`` comes from :func:`config.stage_config`; ``given``: the keys the run or the command set."""
    from ..data.records import load_records
    from ..data.splits import SplitManifest
    from ..tasks import make_task

    run_dir, e, rollout, task = Path(cfg.run_dir), cfg.eval, cfg.rollout, make_task(cfg.task)
    # Pixel limits: the run's or the command's, else the checkpoint processor's own (a run dir
    # without a config, checkpoints trained elsewhere)
    pixels = cfg.model if any(k.startswith("model.") for k in given) else None
    data_dir, image_root = dataset_of(cfg)
    records = {r.sample_id: r for r in load_records(str(data_dir / "records.jsonl"), image_root, task.schema)}
    manifest = SplitManifest.load(str(data_dir / "splits.json"))
    if e.split not in manifest.splits:
        raise ValueError(f"eval.split: {e.split!r} not in {sorted(manifest.splits)}")
    ids = manifest.samples(e.split)
    samples = [records[i] for i in (ids[:e.limit] if e.limit else ids)]
    summary = evaluate_checkpoint(
        Path(e.model) if e.model else default_model(run_dir, e.name), samples,
        run_dir / "eval" / e.name / f"{e.split}.jsonl",
        single_temperature=rollout.eval_single_temperature, group_temperature=rollout.eval_group_temperature,
        group_size=rollout.eval_group_size, max_new_tokens=rollout.max_response_tokens,
        top_p=rollout.top_p, seed=e.seed, batch_size=e.batch_size,
        max_pixels=pixels and pixels.max_pixels, min_pixels=pixels and pixels.min_pixels,
        config={"run_dir": str(run_dir), "name": e.name, "limit": e.limit},
        device=cfg.trainer.device, split=e.split, prompt_builder=task.student_context,
        reward=task.reward, progress=True)
    print(json.dumps(summary, indent=1))
    return summary
