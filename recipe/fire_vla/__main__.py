"""Hydra entry: ``python -m recipe.fire_vla [stage=sft] [algorithm=grpo] [+round=k] key=value ...``.

* ``stage=sft``                      the common initial checkpoint (run_dir/sft/model)
* ``algorithm=grpo``                 the standard GRPO baseline (run_dir/grpo)
* ``+round=k`` (algorithm=fire)      FIRE-VLA round k (run_dir/fire/round{k})
"""

from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig

from .config import as_config, register_configs

register_configs()


def run(cfg: DictConfig) -> dict:
    from .engine.trainer import Trainer
    from .pipeline import RunLayout, rl_job, run_sft_stage

    c = as_config(cfg)
    layout = RunLayout(c.run_dir)
    if c.stage == "sft":
        return run_sft_stage(c, layout)   # each job writes its config.json when it starts training
    if c.stage != "rl":
        raise ValueError(f"stage: expected 'sft' or 'rl', got {c.stage!r}")
    return Trainer(c, rl_job(c, layout)).run()


@hydra.main(config_path="../../conf", config_name="fire_vla", version_base=None)
def main(cfg: DictConfig) -> None:
    from .validation import exit_on_invalid

    exit_on_invalid(cfg)   # before any data, model or Ray work
    summary = run(cfg)
    print(json.dumps({k: v for k, v in summary.items() if k != "prompt_ids_in_order"}, indent=1))


if __name__ == "__main__":
    main()
