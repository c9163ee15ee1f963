# @package _global_
# Paper scale (Sec. 4.1, App. B): 1,200 RL prompts, 75 updates per round, batch 8 x G=4.
data:
  rl_prompts: 1200
  calib_samples: 256
  calib_scenes: 37
  eval_scenes: 150
optim:
  lr: 5.0e-7
rollout:
  max_response_tokens: 384
model:
  # meant for a real model (model.path); with model=tiny the schema's random sizes, as before (the
  # shipped reader has the demo's sizes)
  tiny_base: random
