"""Round controller (paper Sec. 3.5, Eq. 9; App. B "Round schedule").

``python -m recipe.fire_vla.rounds rounds=2 [key=value ...]`` launches
``python -m recipe.fire_vla +round=k`` for k = 1..rounds as separate jobs, one after another:
round k starts from round k-1's merged checkpoint with a teacher frozen from the same weights,
a fresh optimizer and a fresh scheduler. A finished round (``done.json`` whose weights hash matches
its merged model) is skipped on re-run when the settings are its own (a setting that changes it is
refused, naming the key; ``trainer.resume=never`` trains it again);
an interrupted one resumes from its last checkpoint (``trainer.resume=auto``).
Provenance of all rounds goes to ``run_dir/fire/rounds.json``.
"""

from __future__ import annotations

import json
import sys

from .config import as_config, compose_config
from .engine.checkpoints import weights
from .files import atomic_write_json, read_json
from .layout import RunLayout
from .saved_config import finished_job, not_read_by
from .signals import controller_main, run_child
from .validation import exit_on_invalid


def round_provenance(layout: RunLayout, rounds: int) -> dict:
    """Per round: its ``done.json`` (weights hashes, prompt ids in order, routed counts)."""
    per_round = []
    for k in range(1, rounds + 1):
        done = layout.fire_round(k) / "done.json"
        per_round.append(read_json(done) if done.exists() else {"round": k, "finished": False})
    finished = [r for r in per_round if r.get("finished", True)]
    return {
        "rounds": per_round,
        "total_updates": sum(r["updates"] for r in finished),
        "total_rollouts": sum(r["rollouts"] for r in finished),
        "routed_groups": [r.get("routed_groups") for r in per_round],
        "routed_responses": [r.get("routed_responses") for r in per_round],
    }


def round_command(k: int, rounds: int, overrides: list[str]) -> list[str]:
    """The job launch of round ``k``. ``init_checkpoint`` names where round 1 starts; later rounds
    start from the previous round's merged checkpoint, so they never get it."""
    skip = ("rounds=", "algorithm=") + (("init_checkpoint=",) if k > 1 else ())
    child = [o for o in overrides if not o.lstrip("+~").startswith(skip)]
    return [sys.executable, "-m", "recipe.fire_vla", "algorithm=fire", f"rounds={rounds}", f"+round={k}", *child]


def run_rounds(overrides: list[str]) -> dict:
    cfg = compose_config(overrides)  # validates every override before any job starts
    exit_on_invalid(cfg)
    layout = RunLayout(cfg.run_dir)
    for k in range(1, cfg.rounds + 1):
        out = layout.fire_round(k)
        done = weights.trusted_summary(out / "done.json", out / "model", "final_weights_sha256")
        # skipped only when it is the round these settings would train (a changed one is refused)
        launch = as_config(compose_config(round_command(k, cfg.rounds, overrides)[3:]))
        try:
            finished = finished_job(out, launch, done, f"round {k}", ignore=not_read_by(launch))
        except ValueError as err:
            raise SystemExit(f"error: {err}") from None
        if finished is not None:
            print(f"round {k}: finished, skipped")
            continue
        print(f"round {k}: launching", flush=True)
        code = run_child(round_command(k, cfg.rounds, overrides))
        if code:
            raise SystemExit(f"round {k}: its job exited with status {code}")
    provenance = round_provenance(layout, cfg.rounds)
    atomic_write_json(layout.rounds_file, provenance)
    return provenance


def main(argv: list[str] | None = None) -> None:
    provenance = controller_main(run_rounds, argv, __doc__)
    print(json.dumps({k: v for k, v in provenance.items() if k != "rounds"}, indent=1))


if __name__ == "__main__":
    main()
