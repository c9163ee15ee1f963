# FIRE-VLA: GRPO for every group + routed privileged self-distillation (Eq. 8).
name: fire
advantage: fire_grpo
loss_terms: [psd]
