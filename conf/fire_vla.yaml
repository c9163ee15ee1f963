# FIRE-VLA main config. Every key is typed by recipe/fire_vla/config.py (FireVLAConfig).
defaults:
  - fire_vla_schema
  - task: driving
  - model: tiny
  - data: synthetic
  - algorithm: fire
  - preset: demo
  # task-specific sizes of a preset, when a task needs them (conf/preset_task/<preset>_<task>.yaml)
  - optional preset_task: ${preset}_${task}
  - _self_

run_dir: runs/default

hydra:
  run:
    dir: ${run_dir}/hydra/${now:%Y%m%d-%H%M%S-%f}
  job:
    chdir: false
  help:
    app_name: fire-vla   # `fire-vla --help` (= python -m recipe.fire_vla --help)
    # Hydra's default help lists every config group (verl's own, which is not a job option, among
    # them) and dumps the whole config; this says what a user types instead.
    template: |-
      fire-vla: FIRE-VLA's jobs, one stage per command (python -m recipe.fire_vla ... is the same).

      Training:
        fire-vla stage=sft                   the common SFT checkpoint (RUN/sft/model)
        fire-vla algorithm=grpo              the GRPO baseline (RUN/grpo)
        fire-vla +round=K                    FIRE-VLA round K of rounds=N (RUN/fire/roundK)
        fire-vla stage=pretrain              the tiny base that reads its context (RUN/pretrain)
      Reading a run (its saved settings, the command's on top):
        fire-vla stage=eval eval.name=sft|grpo|fire [eval.split=...]
        fire-vla stage=calibrate             the frozen persistent-failure detector
        fire-vla stage=report                RUN/report/report.md and report.html
      Controllers (their own --help):
        python -m recipe.fire_vla.rounds     every round as its own job, skipping finished ones
        python -m recipe.fire_vla.study      arms x training seeds from one SFT checkpoint
        python -m recipe.fire_vla.demo       the whole pipeline (make demo)

      Options are key=value (run_dir=DIR optim.lr=1e-6 trainer.world_size=2 ...), typed in
      recipe/fire_vla/config.py. Groups (group=option):
        preset=demo|smoke|paper   task=driving|reaching   model=tiny|qwen2_5_vl_3b
        data=synthetic|nuscenes   algorithm=fire|grpo
      Sections: run_dir stage rounds init_checkpoint task model data algorithm optim rollout
      trainer sft pretrain eval study. Print the composed config: fire-vla --cfg job
