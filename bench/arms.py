"""What the side-by-side benches share (``bench_vs_trl.py``, ``bench_sft.py``): the command line,
each arm in a fresh process (no warm caches, Ray or threads carried from one arm to the next), the
arms alternated over repeats so that the machine's drift falls on both, and the printed spans.

A bench script calls :func:`arm_parser`, then :func:`run_here` (it is the child process of one
arm: it runs that arm and writes its ``result.json``), else :func:`chosen_arms` and
:func:`alternate`, whose ``run_one(arm, repeat)`` is usually :func:`fresh_process`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def arm_parser(description: str, arms: Sequence[str], run_dir: str) -> argparse.ArgumentParser:
    """``--repeats``, ``--arms``, ``--run-dir`` and the child's own ``--arm`` / ``--out``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--repeats", type=int, default=2, help="rounds of the alternated arms")
    parser.add_argument("--arms", default=",".join(arms), help=f"comma-separated subset of {','.join(arms)}")
    parser.add_argument("--run-dir", default=run_dir)
    parser.add_argument("--arm", choices=arms, help=argparse.SUPPRESS)  # internal: run one arm here
    parser.add_argument("--out", help=argparse.SUPPRESS)
    return parser


def run_here(args, run: Callable[[str, Path], dict]) -> bool:
    """In an arm's child process (``--arm``): ``run(arm, out)``'s result written to
    ``out/result.json``; True. In the driver: False."""
    if not args.arm:
        return False
    out = Path(args.out)
    (out / "result.json").write_text(json.dumps(run(args.arm, out)))
    return True


def chosen_arms(parser: argparse.ArgumentParser, args, arms: Sequence[str], make_target: str) -> list[str]:
    """``--arms`` checked against ``arms`` (and ``--repeats``); TRL importable when its arm runs."""
    chosen = [a for a in args.arms.split(",") if a]
    unknown = sorted(set(chosen) - set(arms))
    if unknown or args.repeats < 1:
        parser.error(f"--arms: unknown {unknown} (choose from {list(arms)})" if unknown else "--repeats must be >= 1")
    if "trl" in chosen:
        try:
            import trl  # noqa: F401
        except ImportError:
            raise SystemExit(
                f"the TRL arm needs the bench extra: run `make {make_target}` (builds .venv-trl), or "
                "pip install -c constraints.txt -e '.[bench]'"
            ) from None
    return chosen


def alternate(arms: Sequence[str], repeats: int, run_one: Callable[[str, int], dict]) -> dict[str, list[dict]]:
    """Every arm once per repeat, in order (arm A, arm B, arm A, ...): ``{arm: [result per repeat]}``."""
    runs: dict[str, list[dict]] = {arm: [] for arm in arms}
    for repeat in range(repeats):
        for arm in arms:
            runs[arm].append(run_one(arm, repeat))
    return runs


def fresh_process(script: str, out: Path, title: str, argv: Sequence[str]) -> dict:
    """``script --out out *argv`` in a fresh Python process, from the project root, into an
    emptied ``out``; its ``result.json``."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    print(f"\n=== {title} ===", flush=True)
    subprocess.run([sys.executable, str(Path(script).resolve()), "--out", str(out), *argv], check=True, cwd=ROOT)
    return json.loads((out / "result.json").read_text())


def span(values: Sequence[float], digits: int = 2) -> str:
    """The median, with the range over repeats when there is more than one."""
    lo, mid, hi = min(values), statistics.median(values), max(values)
    f = f"{{:.{digits}f}}"
    return f.format(mid) if len(values) == 1 else f"{f.format(mid)} [{f.format(lo)}-{f.format(hi)}]"


def write_summary(path: Path, summary: dict) -> None:
    path.write_text(json.dumps({"argv": sys.argv[1:], **summary}, indent=1))
    print(f"-> {path}")
