"""Removed: ``python -m recipe.fire_vla.calibrate --run-dir RUN ...`` is now
``python -m recipe.fire_vla stage=calibrate run_dir=RUN``, the same Hydra
grammar as training (README, "Evaluation and report"). This module only says so, for one release."""

if __name__ == "__main__":
    raise SystemExit("python -m recipe.fire_vla.calibrate was replaced by: "
                     "python -m recipe.fire_vla stage=calibrate run_dir=RUN"
                     " (the old --flags are config keys now: README, \"Evaluation and report\")")
