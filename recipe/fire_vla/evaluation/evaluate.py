"""Evaluation runner (paper Sec. 4 "Evaluation protocol"): per-sample JSONL for one checkpoint.

For every sample, in the given order, one low-temperature response (n=1, temperature 0.2) and
G stochastic responses (G=4, temperature 0.8) are generated in-process with the rollout's own
sampler (``engine.sampling.sequences.generate``: the G copies share one prompt forward).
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
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fire_plugin.reward import REWARDS
from fire_plugin.trajectory import parse_waypoints

from ..config import JobConfig
from ..engine.training import schedule
from ..files import atomic_write_json, atomic_write_text, job_lock
from .records import read_jsonl, sidecar
from .view import RunView

MODES = ("single", "group")
SCHEMA_VERSION = 1
#: what an invalid candidate's L2 is measured from: all-zero waypoints (the ego stays put)
FALLBACK = "zeros"


# --- scoring ---------------------------------------------------------------------------------


def derive_seed(seed: int, batch_index: int, mode: str) -> int:
    """The generation seed of one batch: a function of ``(seed, batch index, mode)`` only."""
    if mode not in MODES:
        raise ValueError(f"derive_seed: mode must be one of {MODES}, got {mode!r}")
    # the training rule (engine.training.schedule.derive_seed): the batch is the step, the mode a parallel stream
    return schedule.derive_seed(int(seed), step=int(batch_index), rank=MODES.index(mode))


def score_candidate(
    text: str, gt: np.ndarray, fallback: np.ndarray, score_fn: Callable, finished: bool = True, num_tokens: int = 0
) -> dict:
    """The JSONL candidate record of one response (see module docstring); ``score_fn`` is the
    task's reward (verl's ``compute_score`` signature), valid only when the answer also parses."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = parse_waypoints(text, num_points=gt.shape[0], dim=gt.shape[1])
    scored = score_fn("eval", text, gt.tolist())
    valid = pred is not None and bool(scored["valid"])
    used = pred if valid else fallback
    l2 = np.linalg.norm(used - gt, axis=-1)
    return {
        "text": text,
        "finished": bool(finished),
        "num_tokens": int(num_tokens),
        "waypoints": pred.tolist() if valid else None,
        "valid": valid,
        "reward": float(scored["score"]) if valid else 0.0,
        "l2": l2.tolist(),
        "avg_l2": float(l2.mean()),
    }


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


def eval_settings(view: RunView, model_path, samples: Sequence, pixels=None, config: dict | None = None) -> dict:
    """What one evaluation of ``model_path`` on ``samples`` is, before any model is loaded: the
    run's ``rollout.eval_*`` sampling and ``eval.*`` batching, the task's prompt and reward
    (``view``), ``pixels`` (a ``model`` section whose limits override the checkpoint processor's)."""
    cfg, task = view.config, view.task
    build = task.student_context
    return {
        "schema_version": SCHEMA_VERSION,
        "model_path": os.path.abspath(os.fspath(model_path)),
        "split": cfg.eval.split,
        "num_samples": len(samples),
        "sample_ids_sha256": _sample_ids_digest(samples),
        "seed": cfg.eval.seed,
        "seed_rule": "seed + 100003 * batch_index + 7919 * mode (0=single, 1=group)",
        "batch_size": cfg.eval.batch_size,
        "max_pixels": pixels and pixels.max_pixels,
        "min_pixels": pixels and pixels.min_pixels,
        "fallback": FALLBACK,
        "prompt_builder": f"{build.__module__}.{build.__qualname__}",
        "reward": task.reward,
        "dtype": "None",
        "config": config or {},
    }


def _eval_sampling(roll, settings: dict, tokenizer) -> dict:
    """``{mode: Sampling}`` of the run's ``rollout.eval_*``; each mode's full generation settings go
    into ``settings[mode]``."""
    from ..engine.sampling.sequences import Sampling, generation_settings

    # What generate() uses, all of it (the checkpoint's generation_config.json is never applied).
    sampling = {
        mode: Sampling(t, roll.top_p, roll.max_response_tokens)
        for mode, t in (("single", roll.eval_single_temperature), ("group", roll.eval_group_temperature))
    }
    for mode, n in (("single", 1), ("group", roll.eval_group_size)):
        settings[mode] = {"n": n, **generation_settings(sampling[mode], tokenizer)}
    return sampling


def _generate_batches(
    view: RunView, model, processor, samples: Sequence, sampling: dict, partial: Path, n_done: int, out: Path, progress
) -> None:
    """Generate and score the batches after the ``n_done`` resumed samples, appending each batch's
    lines to ``partial`` (fsynced, so that an interruption loses at most the batch in flight)."""
    import torch

    batch_size = view.config.eval.batch_size
    n_batches = -(-len(samples) // batch_size)
    batches = range(n_batches if n_done == len(samples) else n_done // batch_size, n_batches)
    with torch.no_grad(), open(partial, "a", encoding="utf-8") as fh:
        for b in tqdm(batches, desc=f"eval {out.parent.name}/{out.stem}", disable=not progress, dynamic_ncols=True):
            lines = _batch_lines(view, model, processor, samples, b, sampling)
            fh.write("".join(line + "\n" for line in lines))
            fh.flush()
            os.fsync(fh.fileno())


def _finish(out: Path, partial: Path, config_path: Path, started: float, resumed: int, dev) -> dict:
    """Move the complete ``partial`` to ``out`` and write its summary sidecar; returns the summary."""
    os.replace(partial, out)
    summary = summarize(read_jsonl(out))
    summary.update(
        seconds=round(time.perf_counter() - started, 3),
        resumed_samples=resumed,
        jsonl=str(out),
        config=str(config_path),
        device=str(dev),
    )
    atomic_write_json(sidecar(out, "summary"), summary)
    return summary


def evaluate_checkpoint(
    view: RunView,
    model_path,
    samples: Sequence,
    out_jsonl,
    *,
    pixels=None,
    config: dict | None = None,
    resume: bool = True,
    progress: bool = False,
) -> dict:
    """Generate and score single-sample and G-sample responses for ``samples``; write the JSONL.

    ``samples`` are task records (``future`` = ground truth) in the evaluation order, sampled and
    scored as :func:`eval_settings` says; ``eval.batch_size`` samples share one generate call per
    mode (the group call holds ``batch_size * G`` responses). ``config`` (e.g. the run's name and
    limit) is stored in the config sidecar. Returns the summary (also ``<split>.summary.json``).
    """
    import torch
    import transformers

    from ..engine.models.model import load_model_and_processor
    from ..engine.sampling.sequences import response_budget

    roll, batch_size = view.config.rollout, view.config.eval.batch_size
    if not samples:
        raise ValueError("evaluate_checkpoint: no samples")
    out = Path(out_jsonl)
    settings = eval_settings(view, model_path, samples, pixels, config)
    # a second evaluation writing this file fails at once, naming the first (files.job_lock)
    with job_lock(out, f"evaluation of {model_path}"):
        started = time.perf_counter()
        dev = _device(view.config.trainer.device)
        model, processor = load_model_and_processor(
            model_path, device=dev, max_pixels=settings["max_pixels"], min_pixels=settings["min_pixels"]
        )
        model.eval()
        sampling = _eval_sampling(roll, settings, processor.tokenizer)
        response_budget(
            processor.tokenizer, [s.future for s in samples], roll.max_response_tokens, f"evaluation {out.name}"
        )
        config_path, partial = sidecar(out, "config"), out.with_name(out.name + ".partial")
        same_run = config_path.exists() and json.loads(config_path.read_text()).get("settings") == settings
        done = _resume_rows(partial, samples, batch_size) if resume and same_run else []
        atomic_write_json(
            config_path,
            {"settings": settings, "versions": {"torch": torch.__version__, "transformers": transformers.__version__}},
        )
        atomic_write_text(partial, "".join(line + "\n" for line in done))
        _generate_batches(view, model, processor, samples, sampling, partial, len(done), out, progress)
        return _finish(out, partial, config_path, started, len(done), dev)


def _batch_lines(view: RunView, model, processor, samples: Sequence, b: int, sampling: dict) -> list[str]:
    """The JSON lines of batch ``b``: one single-sample and G group responses per sample, scored."""
    from fire_plugin.privileged import forbidden_content

    from ..engine.sampling.sequences import Sampling, generate

    size, G, seed = view.config.eval.batch_size, view.config.rollout.eval_group_size, view.config.eval.seed
    batch = samples[b * size : (b + 1) * size]
    messages = [view.task.student_context(s) for s in batch]
    banned = [forbidden_content(s.future) for s in batch]
    seeded = {
        mode: Sampling(sp.temperature, sp.top_p, sp.max_new_tokens, derive_seed(seed, b, mode))
        for mode, sp in sampling.items()
    }
    single = generate(model, processor, messages, seeded["single"], forbidden=banned)
    group = generate(
        model,
        processor,
        [m for m in messages for _ in range(G)],
        seeded["group"],
        forbidden=[f for f in banned for _ in range(G)],
    )
    score_fn, lines = REWARDS.get(view.task.reward), []
    for i, sample in enumerate(batch):
        gt = np.asarray(sample.future, dtype=np.float64)
        fill = np.zeros(gt.shape)  # FALLBACK: the ego stays put
        cands = [
            score_candidate(r.text, gt, fill, score_fn, r.finished, len(r.token_ids))
            for r in [single[i], *group[i * G : (i + 1) * G]]
        ]
        lines.append(
            json.dumps(
                {
                    "index": b * size + i,
                    "sample_id": sample.sample_id,
                    "scene_id": sample.scene_id,
                    "gt": gt.tolist(),
                    "single": cands[0],
                    "group": cands[1:],
                }
            )
        )
    return lines


def summarize(rows: Sequence[dict]) -> dict:
    """Headline numbers of a JSONL: means, invalid counts (every candidate counted)."""
    single = [r["single"] for r in rows]
    group = [c for r in rows for c in r["group"]]
    return {
        "samples": len(rows),
        "single": {
            "reward": float(np.mean([c["reward"] for c in single])),
            "avg_l2": float(np.mean([c["avg_l2"] for c in single])),
            "invalid": sum(not c["valid"] for c in single),
            "candidates": len(single),
        },
        "group": {
            "reward": float(np.mean([np.mean([c["reward"] for c in r["group"]]) for r in rows])),
            "avg_l2": float(np.mean([np.mean([c["avg_l2"] for c in r["group"]]) for r in rows])),
            "invalid": sum(not c["valid"] for c in group),
            "candidates": len(group),
        },
    }


# --- the stage -------------------------------------------------------------------------------------


def method_checkpoint(layout, name: str, rounds: int) -> Path:
    """The finished checkpoint of method ``name``: for ``fire`` the last configured round's
    (``rounds``), whose ``done.json`` matches its weights; an unfinished round is one error naming
    it, so that an earlier round is never evaluated under the method's name."""
    if name != "fire":
        return layout.method_model(name, rounds)
    from ..engine.checkpoints.weights import trusted_summary

    for k in range(1, rounds + 1):
        job = layout.fire_round(k)
        if trusted_summary(job / "done.json", layout.merged(job), "final_weights_sha256") is None:
            raise ValueError(
                f"eval.name=fire: FIRE-VLA is the last of rounds={rounds}, but round {k} is not finished "
                f"({job} has no done.json matching its model): finish it (python -m recipe.fire_vla.rounds "
                f"rounds={rounds}), or evaluate a model of your choice with eval.model=DIR"
            )
    return layout.method_model(name, rounds)


def run_eval(cfg: JobConfig, given: frozenset = frozenset()) -> dict:
    """``stage=eval``: one checkpoint (``eval.model``, else the run layout's for ``eval.name``) on
    ``eval.split`` of the run's dataset, sampled with the run's ``rollout.eval_*`` settings.
    ``cfg`` comes from :func:`saved_config.stage_config`; ``given``: the keys the run or the command set."""
    from ..data.records import load_records
    from ..data.splits import SplitManifest

    view = RunView.of(cfg)
    e, layout = cfg.eval, view.layout
    # Pixel limits: the run's or the command's, else the checkpoint processor's own (a run dir
    # without a config, checkpoints trained elsewhere)
    pixels = cfg.model if any(k.startswith("model.") for k in given) else None
    data_dir, image_root = view.dataset()
    records = {r.sample_id: r for r in load_records(str(data_dir / "records.jsonl"), image_root, view.task.schema)}
    manifest = SplitManifest.load(str(data_dir / "splits.json"))
    if e.split not in manifest.splits:
        raise ValueError(f"eval.split: {e.split!r} not in {sorted(manifest.splits)}")
    ids = manifest.samples(e.split)
    samples = [records[i] for i in (ids[: e.limit] if e.limit else ids)]
    summary = evaluate_checkpoint(
        view,
        Path(e.model) if e.model else method_checkpoint(layout, e.name, cfg.rounds),
        samples,
        layout.eval_records(e.name, e.split),
        pixels=pixels,
        config={"run_dir": str(layout.root), "name": e.name, "limit": e.limit},
        progress=True,
    )
    print(json.dumps(summary, indent=1))
    return summary
