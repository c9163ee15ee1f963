# Standard GRPO baseline: same loop, no router, no teacher.
name: grpo
advantage: grpo
loss_terms: []
