# @package _global_
# Seconds-sized run of the whole chain, for tests: the same structure as demo and paper.
data:
  num_scenes: 6
  samples_per_scene: 4
  image_size: 56
  rl_prompts: 8
  calib_samples: 4
  calib_scenes: 1
  eval_scenes: 1
model:
  tiny_base: random        # the seconds-sized model the tests train (the reader's sizes are the demo's)
  tiny_vocab_size: 512
trainer:
  prompts_per_update: 2
  micro_batch_size: 2
  save_every: 1
algorithm:
  group_size: 2
optim:
  lr: 1.0e-3
  warmup_ratio: 1.0        # warm-up spans a whole round: makes a scheduler restart visible
rollout:
  max_response_tokens: 16
  eval_group_size: 2
sft:
  max_steps: 3
  eval_samples: 2
