"""Removed: ``python -m recipe.fire_vla.evaluate --run-dir RUN ...`` is now
``python -m recipe.fire_vla stage=eval run_dir=RUN eval.name=sft eval.split=evaluation``, the same Hydra
grammar as training (README, "Evaluation and report"). This module only says so, for one release."""

if __name__ == "__main__":
    raise SystemExit("python -m recipe.fire_vla.evaluate was replaced by: "
                     "python -m recipe.fire_vla stage=eval run_dir=RUN eval.name=sft eval.split=evaluation"
                     " (the old --flags are config keys now: README, \"Evaluation and report\")")
