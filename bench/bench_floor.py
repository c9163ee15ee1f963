"""Where one update's time goes, part by part, beside the compute floor of each part on this CPU.

    .venv/bin/python bench/bench_floor.py [--run-dir /tmp/fire_bench_trl] [--repeats 3] [key=value ...]

In one process, without Ray, on ``make bench-trl``'s work (its run dir's SFT checkpoint: built
there by ``make bench-trl`` or by this script, ~3 min on first use; 8 prompts x G=4 of the GRPO
job's second update, T=1.0, <= 128 new tokens): the rollout's prompt forward (prefill) and decode
steps, the update's forward/backward at ``trainer.micro_batch_size``, and the teacher's forward
over every response (FIRE with all groups routed). Each part's floor is its matmul FLOPs (2 x
parameters x tokens forward, 3x that with the backward) at the fp32 matmul rate this CPU reaches
on the model's own shapes (measured here first), and for a decode step the larger of that and the
bytes it must read (the weights, plus every row's keys and values) at the measured memory rate.
Prints medians over ``--repeats``; the Ray hop and batch assembly are what ``bench_update.py``
measures. Timings only mean something on a machine nothing else is using.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rate(fn, work: float, repeats: int = 30) -> float:
    for _ in range(3):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return work * repeats / (time.perf_counter() - start)


def machine_rates(hidden: int, intermediate: int) -> tuple[float, float]:
    """``(fp32 matmul FLOP/s on [4096, hidden] x [hidden, intermediate], memory bytes/s of a copy)``."""
    x, w = torch.randn(4096, hidden), torch.randn(hidden, intermediate)
    flops = _rate(lambda: x @ w, 2.0 * x.shape[0] * hidden * intermediate)
    big = torch.randn(64 * 2**20 // 4)
    out = torch.empty_like(big)
    bandwidth = _rate(lambda: out.copy_(big), 2.0 * big.numel() * 4)  # read + write
    return flops, bandwidth


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", default="/tmp/fire_bench_trl")
    parser.add_argument("--repeats", type=int, default=3)
    args, overrides = parser.parse_known_args()
    from bench_vs_trl import bench_config, grpo_job, prepare_start  # the same work as make bench-trl

    from recipe.fire_vla.engine.models.model import chat_inputs, load_model_and_processor
    from recipe.fire_vla.engine.sampling import shared_prompt as SP
    from recipe.fire_vla.engine.sampling.sequences import (
        Sampling,
        _model_inputs,
        generate,
        grouped_response_logits,
        token_logprobs,
        vision_token_ids,
    )
    from recipe.fire_vla.engine.training.trainer import update_order

    args.updates = 6
    cfg = bench_config(args, overrides, "grpo")
    print(prepare_start(cfg))
    job = grpo_job(cfg)
    model, processor = load_model_and_processor(
        job.init_path, dtype=torch.float32, max_pixels=cfg.model.max_pixels, min_pixels=cfg.model.min_pixels
    )
    text = model.config.get_text_config()
    flops_s, bytes_s = machine_rates(text.hidden_size, text.intermediate_size)
    params = sum(p.numel() for p in model.model.language_model.parameters()) + model.lm_head.weight.numel()
    P, G = cfg.trainer.prompts_per_update, cfg.algorithm.group_size
    samples = [job.samples[i] for i in update_order(len(job.samples), P, 2, job.shuffle_seed)[1]]
    messages = [m for s in samples for m in [job.task.student_context(s)] * G]
    sampling = Sampling(cfg.rollout.temperature, cfg.rollout.top_p, cfg.rollout.max_response_tokens, seed=1)

    # the rollout; its prompt forward is timed again alone, the decode steps are the rest
    model.eval()
    rollout_s, responses = timed(lambda: generate(model, processor, messages, sampling), args.repeats)
    inputs = _model_inputs(chat_inputs(processor, SP.distinct_prompts(messages)[0]))
    with torch.no_grad():
        positions, _, _ = SP.prompt_positions(model, inputs)
        prefill_s, _ = timed(
            lambda: model(**inputs, position_ids=positions, use_cache=True, logits_to_keep=1), args.repeats
        )
    lengths = [len(r.token_ids) for r in responses]
    steps = max(lengths)
    prompt_tokens = int(inputs["attention_mask"].sum())
    response_tokens = sum(lengths)
    decode_s = rollout_s - prefill_s

    # the update: forward + backward over every response, micro-batches as the recipe runs them
    micro = cfg.trainer.micro_batch_size
    banned = vision_token_ids(processor.tokenizer)
    ids = [r.token_ids for r in responses]

    def update():
        model.train()
        for lo in range(0, len(ids), micro):
            logits, rid, mask = grouped_response_logits(
                model, processor, messages[lo : lo + micro], ids[lo : lo + micro]
            )
            (-(token_logprobs(logits, rid, 1.0, banned_ids=banned) * mask).sum() / response_tokens).backward()
        model.zero_grad(set_to_none=True)

    update_s, _ = timed(update, args.repeats)
    teacher_messages = [job.task.teacher_context(s, job.task.student_context(s)) for s in samples for _ in range(G)]

    @torch.no_grad()
    def teacher():
        model.eval()
        for lo in range(0, len(ids), micro):
            grouped_response_logits(
                model, processor, teacher_messages[lo : lo + micro], ids[lo : lo + micro], privileged=True
            )

    teacher_s, _ = timed(teacher, args.repeats)

    # floors: matmul FLOPs at the measured rate; a decode step also reads weights + keys/values
    kv_bytes_per_column = (
        2 * text.num_key_value_heads * (text.hidden_size // text.num_attention_heads) * 4 * text.num_hidden_layers
    )
    forward_flops = 2.0 * params * (prompt_tokens + response_tokens)
    decode_flops = 2.0 * params * response_tokens
    # each step reads the weights, each distinct prompt's keys/values once and each row's own so far
    decode_bytes = steps * params * 4 + kv_bytes_per_column * (
        steps * prompt_tokens + sum(n * (n + 1) / 2 for n in lengths)
    )
    rows = [
        ("rollout: prompt forward (prefill)", prefill_s, 2.0 * params * prompt_tokens / flops_s),
        (
            f"rollout: {steps} decode steps ({len(ids)} rows)",
            decode_s,
            max(decode_flops / flops_s, decode_bytes / bytes_s),
        ),
        (f"update forward+backward (micro {micro})", update_s, 3 * forward_flops / flops_s),
        ("teacher forward (all responses routed)", teacher_s, forward_flops / flops_s),
    ]
    print(
        f"\nthis CPU: fp32 matmul {flops_s / 1e9:.0f} GFLOP/s on the model's MLP shape, memory copy "
        f"{bytes_s / 1e9:.1f} GB/s, {torch.get_num_threads()} threads; text model + lm_head {params / 1e6:.2f}M "
        f"parameters; {P} prompts x G={G}: {prompt_tokens} prompt tokens, {response_tokens} response tokens "
        f"(longest {steps})"
    )
    print(f"{'part':<46}{'s':>8}{'floor s':>9}{'x floor':>9}")
    for name, seconds, floor in rows:
        print(f"{name:<46}{seconds:>8.3f}{floor:>9.3f}{seconds / floor:>9.1f}")
    total = sum(s for _, s, _ in rows[:3])
    print(
        f"GRPO update (rollout + update, no Ray): {total:.3f} s; floor {sum(f for *_, f in rows[:3]):.3f} s; "
        f"FIRE adds the teacher: x{(total + teacher_s) / total:.2f}"
    )


if __name__ == "__main__":
    main()
