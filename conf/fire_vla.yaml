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
