"""The project's driving records as verl's RL parquet (docs/verl.md, Data).

```
python -m recipe.fire_vla.data.to_verl --data data/synthetic --out data/verl [--round 1] [--val-samples 256]
```

reads ``DATA/records.jsonl`` + ``DATA/splits.json`` and writes ``OUT/train.parquet`` (round k's
RL prompts, ``round_prompts``) and ``OUT/val.parquet`` (the evaluation split), one row per sample
as verl's ``RLHFDataset`` reads it:

* ``prompt``: one user turn ``"<image>" + ego history + task`` (verl puts the image where
  ``<image>`` stands, giving the same messages as :func:`~recipe.fire_vla.data.prompts.student_context`);
* ``images``: ``[{"bytes": <the image file's bytes>}]`` (verl opens them with PIL);
* ``reward_model.ground_truth``: the 6 future waypoints as a JSON list (the reward, Eq. 1, and
  the privileged teacher context, Eq. 5);
* ``data_source`` ``fire_vla``; ``extra_info``: ``index``, ``sample_id``, ``scene_id``, ``split``.

Needs pyarrow (installed with verl: run it in the verl environment). Files are written atomically.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path

from ..files import open_rgb
from .prompts import prompt_text
from .records import DrivingSample, load_records
from .splits import SplitManifest, round_prompts

DATA_SOURCE = "fire_vla"
IMAGE_PLACEHOLDER = "<image>"  # verl's RLHFDataset marker for the next entry of ``images``


def verl_row(sample: DrivingSample, index: int, split: str) -> dict:
    """One verl RL row for ``sample`` (module doc), the image embedded as bytes, decoded here first:
    a file PIL cannot read fails now, naming it and the sample, not in verl's dataset mid-run."""
    try:
        open_rgb(sample.image)
    except ValueError as err:
        raise ValueError(f"sample {sample.sample_id}: {err}") from None
    with open(sample.image, "rb") as handle:
        image_bytes = handle.read()
    return {
        "data_source": DATA_SOURCE,
        "prompt": [{"role": "user", "content": IMAGE_PLACEHOLDER + prompt_text(sample)}],
        "images": [{"bytes": image_bytes}],
        "reward_model": {"style": "rule", "ground_truth": json.dumps([[float(v) for v in p] for p in sample.future])},
        "extra_info": {"index": index, "sample_id": sample.sample_id, "scene_id": sample.scene_id, "split": split},
    }


def write_parquet(rows: Sequence[dict], path: Path) -> None:
    """``rows`` as one parquet file, written to a temporary name and renamed (atomic)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise SystemExit("to_verl: needs pyarrow, which comes with verl (pip install -e '.[verl]')") from None
    if not rows:
        raise ValueError(f"to_verl: no samples for {path.name}")
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(pa.Table.from_pylist(list(rows)), tmp)
    os.replace(tmp, path)


def convert(data_dir: str | Path, out_dir: str | Path, round_index: int = 1, val_samples: int = 0) -> dict:
    """Write ``train.parquet`` and ``val.parquet``; returns ``{"train": n, "val": m}``.

    ``val_samples`` > 0 keeps the first that many evaluation samples (in split order)."""
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    for name in ("records.jsonl", "splits.json"):
        if not (data_dir / name).is_file():
            raise FileNotFoundError(
                f"to_verl: {data_dir / name} not found (a dataset dir has records.jsonl "
                "and splits.json, e.g. from python -m recipe.fire_vla.data.synthetic)"
            )
    records = {s.sample_id: s for s in load_records(str(data_dir / "records.jsonl"))}
    manifest = SplitManifest.load(str(data_dir / "splits.json"))
    num_rounds = manifest.sizes["num_rounds"]
    if not 1 <= round_index <= num_rounds:
        raise ValueError(f"to_verl: --round {round_index} is not one of the manifest's rounds 1..{num_rounds}")
    split_ids = {"train": round_prompts(manifest, round_index, num_rounds), "val": manifest.samples("evaluation")}
    if val_samples > 0:
        split_ids["val"] = split_ids["val"][:val_samples]
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = {}
    for split, ids in split_ids.items():
        missing = [i for i in ids if i not in records]
        if missing:
            raise ValueError(
                f"to_verl: splits.json names {len(missing)} samples not in records.jsonl, e.g. {missing[:3]}"
            )
        write_parquet([verl_row(records[i], index, split) for index, i in enumerate(ids)], out_dir / f"{split}.parquet")
        counts[split] = len(ids)
    return counts


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description="Driving records -> verl RL parquet (train/val).")
    p.add_argument("--data", required=True, help="dataset dir with records.jsonl and splits.json")
    p.add_argument("--out", required=True, help="output dir for train.parquet and val.parquet")
    p.add_argument("--round", type=int, default=1, help="RL round whose prompts form train.parquet (default 1)")
    p.add_argument(
        "--val-samples", type=int, default=0, help="keep the first N evaluation samples in val.parquet (default: all)"
    )
    args = p.parse_args(argv)
    counts = convert(args.data, args.out, args.round, args.val_samples)
    print(json.dumps({"out": str(args.out), **counts}))
    return counts


if __name__ == "__main__":
    main()
