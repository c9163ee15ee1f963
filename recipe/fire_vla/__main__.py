"""Hydra entry: ``python -m recipe.fire_vla [stage=sft] [algorithm=grpo] [+round=k] key=value ...``.

* ``stage=sft``                      the common initial checkpoint (run_dir/sft/model)
* ``algorithm=grpo``                 the standard GRPO baseline (run_dir/grpo)
* ``+round=k`` (algorithm=fire)      FIRE-VLA round k (run_dir/fire/round{k})
"""

from __future__ import annotations

import json
from dataclasses import replace

import hydra
from omegaconf import DictConfig

from .config import as_config, register_configs

register_configs()


def run(cfg: DictConfig) -> dict:
    from .engine.trainer import Trainer
    from .pipeline import RunLayout, prepare_data, rl_job, run_sft_stage, starts_from_missing_sft
    from .tasks import make_task

    c = as_config(cfg)
    layout, task = RunLayout(c.run_dir), make_task(c.task)   # the task and the data: built once per launch
    data = prepare_data(c, layout, task)
    if c.stage == "sft":
        return run_sft_stage(c, layout, task, data)   # each stage writes its config.json when it starts training
    if starts_from_missing_sft(c, layout):
        # `+round=1` on an empty run dir: the SFT stage runs first, as its own stage with its own config
        print(f"no SFT checkpoint at {layout.merged(layout.sft)}: running the SFT stage first", flush=True)
        run_sft_stage(replace(c, stage="sft"), layout, task, data)
    return Trainer(c, rl_job(c, layout, task, data)).run()


@hydra.main(config_path="../../conf", config_name="fire_vla", version_base=None)
def main(cfg: DictConfig) -> None:
    from .validation import exit_on_invalid

    exit_on_invalid(cfg)   # before any data, model or Ray work
    summary = run(cfg)
    print(json.dumps({k: v for k, v in summary.items() if k != "prompt_ids_in_order"}, indent=1))


if __name__ == "__main__":
    main()
