# @package _global_
# CPU demo: the paper's structure at a size that runs in minutes on 2 CPUs with the tiny model.
# A random tiny model needs a far larger learning rate than the paper's 5e-7 to move at all.
data:
  num_scenes: 40
  samples_per_scene: 12
  rl_prompts: 96
  calib_samples: 32
  calib_scenes: 4
  eval_scenes: 8
model:
  # h128/2 layers tops out near 80% format-valid answers after SFT; this size reaches > 90%
  tiny_hidden: 192
  tiny_layers: 4
  tiny_heads: 6
  tiny_kv_heads: 2
optim:
  lr: 2.0e-5
rollout:
  max_response_tokens: 128     # the SFT targets are ~100 tiny-tokenizer tokens
sft:
  # measured 2026-12-15 (held-out format validity at T=0.8, 32 prompts): 8 epochs at 2e-3 30/32 in
  # 125 s; 6 at 3e-3 29/32 in 96 s; the former 20 at 1e-3 took 331 s
  lr: 2.0e-3
  epochs: 8
  # a quarter of each batch reads its sample's c^T: student-only SFT at this learning rate erases the
  # reader's copying (teacher NLL with c^T 0.887 vs 0.820 with c^S after it; the reader itself 0.119 vs
  # 2.068, 2026-12-25), so the frozen teacher could not read its <priv> block
  reading_mix: 0.25
