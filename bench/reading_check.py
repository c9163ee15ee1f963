"""Does a model read its privileged context? The teacher-forced NLL (nats/token) of the true answer on a
split of a run's dataset, with the teacher's c^T (image + prompt + <priv>future</priv>) and with the
student's c^S (the same without the block), and the share of samples where c^T at least halves it: the
measurement of tab:teacher_nll, for any model dir, outside a training job.

    .venv/bin/python bench/reading_check.py RUN MODEL_DIR [--split calibration] [--limit 32]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> dict:
    from recipe.fire_vla.data.records import load_records
    from recipe.fire_vla.data.splits import SplitManifest
    from recipe.fire_vla.engine.models.model import load_model_and_processor
    from recipe.fire_vla.engine.training.pretrain import answer_nll
    from recipe.fire_vla.evaluation.view import RunView

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("model", type=Path)
    ap.add_argument("--split", default="calibration")
    ap.add_argument("--limit", type=int, default=32)
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args(argv)
    from recipe.fire_vla.saved_config import stage_config

    cfg, _ = stage_config(["stage=eval", f"run_dir={args.run}"])
    view = RunView.of(cfg)
    data_dir, image_root = view.dataset()
    records = {r.sample_id: r for r in load_records(str(data_dir / "records.jsonl"), image_root, view.task.schema)}
    ids = SplitManifest.load(str(data_dir / "splits.json")).samples(args.split)[: args.limit]
    samples = [records[i] for i in ids]
    task = view.task
    model, processor = load_model_and_processor(
        args.model, dtype=torch.float32, max_pixels=cfg.model.max_pixels, min_pixels=cfg.model.min_pixels
    )
    model.eval()
    targets = [task.sft_target(s) for s in samples]
    out = {}
    with torch.no_grad():
        for name, build in (
            ("c^T", lambda s: task.teacher_context(s, task.student_context(s))),
            ("c^S", task.student_context),
        ):
            values = []
            for lo in range(0, len(samples), args.batch):
                chunk = samples[lo : lo + args.batch]
                values += answer_nll(
                    model, processor, [build(s) for s in chunk], targets[lo : lo + args.batch]
                ).tolist()
            out[name] = values
    priv, plain = np.array(out["c^T"]), np.array(out["c^S"])
    summary = {
        "model": str(args.model),
        "split": args.split,
        "samples": len(samples),
        "nll_privileged": float(priv.mean()),
        "nll_student": float(plain.mean()),
        "halved_fraction": float(np.mean(priv <= 0.5 * plain)),
        "lower_fraction": float(np.mean(priv < plain)),
    }
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
