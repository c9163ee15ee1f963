# @package _global_
# preset=demo with task=reaching: eight (x, y, z) waypoints are ~175 tiny-tokenizer tokens with the
# reasoning sentence (Qwen's pre-tokenizer splits every digit), past demo's 128-token budget.
rollout:
  max_response_tokens: 192
