"""GPU check of the vLLM rollout backend (run by bench/gpu_check_vllm.sh; needs vLLM and a GPU).

Three parts, each in its own process (two vLLM engines in one process would share its global
distributed state):

``--part engine``  a tiny Qwen2.5-VL (head size 64) in fp32 with IEEE dots (``ieee_fp32``), eager:
    HF greedy vs vLLM greedy on the same prompts with images, one of them resized by the
    processors (token ids equal), then
    random changes to the HF weights, ``sync_weights`` (vLLM's ``reload_weights``), and greedy
    again (equal again, and different from before), the pushed lm_head read back from vLLM, and
    temperature-1 samples of one prompt (not all equal, no vision token).
``--part graphs``  the same model in bf16 with vLLM's default compiled/CUDA-graph path
    (``enforce_eager=False``, the config default): vLLM's log-probs of its own greedy tokens vs
    the HF model's in bf16 (mean and max gap within bf16 bounds), the first greedy token equal
    on every prompt, and a push that changes the greedy tokens.
``--part actor``   the ActorWorker wiring in bf16 on one GPU (``rollout.backend=vllm``): rollout,
    one optimizer step with the engine asleep, rollout again; the weights vLLM holds equal the
    actor's, and the greedy responses changed.

Each check prints ``PASS name`` or ``FAIL name: detail``; timings print as ``TIME name seconds``.
The exit status is the number of failed checks.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fire_plugin.privileged import student_messages  # noqa: E402
from fire_plugin.trajectory import format_answer  # noqa: E402
from recipe.fire_vla.engine.models.model import load_model_and_processor  # noqa: E402
from recipe.fire_vla.engine.models.tiny_model import build_tiny_model  # noqa: E402
from recipe.fire_vla.engine.sampling.sequences import Sampling, generate, vision_token_ids  # noqa: E402

FAILED: list[str] = []
PIXELS = {"max_pixels": 56 * 56, "min_pixels": 28 * 28}
LM_HEAD = "language_model.lm_head.weight"  # vLLM's name for HF `lm_head.weight` (its mapper)


def check(name: str, ok: bool, detail: str = "") -> None:
    print(f"PASS {name}" if ok else f"FAIL {name}: {detail}", flush=True)
    if not ok:
        FAILED.append(name)


@contextmanager
def timed(name: str):
    start = time.perf_counter()
    yield
    print(f"TIME {name} {time.perf_counter() - start:.1f}", flush=True)


def prompts(n: int = 4) -> list:
    """``n`` prompts with textured images; the last one is 150x90, which the processors resize."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        size = (90, 150) if i == n - 1 else (56, 56)
        image = Image.fromarray(rng.integers(0, 256, (*size, 3), dtype=np.uint8))
        out.append(student_messages(f"speed {2.0 + i:.1f} m/s. Plan six waypoints.", image=image))
    return out


def build(root: Path) -> str:
    rng = np.random.default_rng(1)
    corpus = [
        f"speed {s:.1f} m/s. Plan six waypoints. keep lane. {format_answer(np.cumsum(rng.uniform(0, 2, (6, 2)), 0))}"
        for s in rng.uniform(1, 9, 40)
    ]
    return str(
        build_tiny_model(
            root / "tiny", corpus, vocab_size=512, hidden=256, heads=4, kv_heads=2, vision_hidden=128, **PIXELS
        )
    )


def same_tokens(name: str, ref: list, got: list) -> None:
    prefix = []
    for a, b in zip(ref, got):
        n = next(
            (k for k, (x, y) in enumerate(zip(a.token_ids, b.token_ids)) if x != y),
            min(len(a.token_ids), len(b.token_ids)),
        )
        prefix.append(n if a.token_ids != b.token_ids else len(a.token_ids))
    equal = all(a.token_ids == b.token_ids for a, b in zip(ref, got))
    check(name, equal, f"matching prefix lengths {prefix} of {[len(a.token_ids) for a in ref]}")


def ieee_fp32() -> None:
    """fp32 dots in IEEE precision on both sides, so greedy tokens can be compared for equality.
    On CUDA vLLM's fp32 attention runs Triton kernels whose ``tl.dot`` rounds its inputs to TF32
    unless ``TRITON_F32_DEFAULT=ieee`` (read when a kernel compiles), and cuDNN's convolutions
    (HF's vision patch embedding) allow TF32 by default; torch's matmuls do not."""
    os.environ["TRITON_F32_DEFAULT"] = "ieee"
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False


def part_engine(root: Path, tokens: int) -> None:
    from recipe.fire_vla.engine.sampling.rollout_vllm import VLLMRollout

    ieee_fp32()  # the engine runs in this process (VLLM_ENABLE_V1_MULTIPROCESSING=0)
    path = build(root)
    model, processor = load_model_and_processor(path, dtype=torch.float32, device="cuda")
    messages, greedy = prompts(), Sampling(temperature=0.0, max_new_tokens=tokens)
    with timed("hf_generate_fp32"):
        hf = generate(model, processor, messages, greedy)
    with timed("vllm_init_fp32"):
        rollout = VLLMRollout(
            path, gpu_memory_utilization=0.25, max_model_len=1024, seed=0, dtype="float32", enforce_eager=True, **PIXELS
        )
    with timed("vllm_generate_fp32"):
        vl = rollout.generate(processor, messages, greedy)
    same_tokens("fp32 greedy: vLLM token ids == HF token ids", hf, vl)
    print("INFO first response", vl[0].token_ids, repr(vl[0].text), flush=True)

    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    with timed("sync_weights"):
        count = rollout.sync_weights(model.state_dict().items())
    check("sync_weights pushed every HF tensor", count == len(model.state_dict()), f"{count}")
    hf2 = generate(model, processor, messages, greedy)
    vl2 = rollout.generate(processor, messages, greedy)
    same_tokens("after sync_weights: vLLM token ids == HF token ids", hf2, vl2)
    check(
        "after sync_weights: greedy outputs changed",
        any(a.token_ids != b.token_ids for a, b in zip(vl, vl2)),
        "vLLM gave the same responses as before the new weights",
    )
    names = rollout.llm.apply_model(lambda m: sorted(n for n, _ in m.named_parameters()))[0]
    if LM_HEAD in names:
        held = rollout.llm.apply_model(lambda m: dict(m.named_parameters())[LM_HEAD].detach().float().cpu())[0]
        check(
            "vLLM lm_head == pushed lm_head (fp32)",
            torch.equal(held, model.lm_head.weight.detach().cpu()),
            f"max diff {(held - model.lm_head.weight.detach().cpu()).abs().max():.3g}",
        )
    else:
        check("vLLM has " + LM_HEAD, False, f"names with lm_head: {[n for n in names if 'lm_head' in n]}")

    sampled = rollout.generate(processor, [messages[0]] * 4, Sampling(temperature=1.0, max_new_tokens=tokens, seed=7))
    check(
        "temperature 1: 4 samples of one prompt are not all equal",
        len({tuple(r.token_ids) for r in sampled}) > 1,
        f"{[r.token_ids for r in sampled]}",
    )
    banned = set(vision_token_ids(processor.tokenizer))
    check("no vision token sampled", not any(banned & set(r.token_ids) for r in sampled + vl + vl2))


# bf16 log-prob gaps between two correct implementations (different kernels and summation orders)
BF16_MEAN_GAP, BF16_MAX_GAP = 0.05, 0.5


def part_graphs(root: Path, tokens: int) -> None:
    from vllm import SamplingParams

    from recipe.fire_vla.engine.models.model import generation_eos_ids
    from recipe.fire_vla.engine.sampling.rollout_vllm import (
        VLLMRollout,
        sampled_logprobs,
        to_sampling_params_kwargs,
        to_vllm_requests,
    )
    from recipe.fire_vla.engine.sampling.sequences import grouped_response_logits, token_logprobs

    path = build(root)
    model, processor = load_model_and_processor(path, dtype=torch.bfloat16, device="cuda")
    messages, greedy = prompts(), Sampling(temperature=0.0, max_new_tokens=tokens)
    with timed("vllm_init_bf16_compiled"):
        rollout = VLLMRollout(
            path,
            gpu_memory_utilization=0.25,
            max_model_len=1024,
            seed=0,
            dtype="bfloat16",
            enforce_eager=False,
            **PIXELS,
        )
    tokenizer = processor.tokenizer
    kwargs = to_sampling_params_kwargs(greedy, generation_eos_ids(tokenizer), vision_token_ids(tokenizer))
    with timed("vllm_generate_bf16_compiled"):
        outputs = rollout.llm.generate(
            to_vllm_requests(processor, messages),
            [SamplingParams(**kwargs, logprobs=0)] * len(messages),
            use_tqdm=False,
        )
    sampled = [list(o.outputs[0].token_ids) for o in outputs]
    theirs = sampled_logprobs(outputs)
    with torch.no_grad():
        logits, padded, _ = grouped_response_logits(model, processor, messages, sampled)
    ours = token_logprobs(logits, padded, 1.0, banned_ids=vision_token_ids(tokenizer)).cpu()
    gaps = torch.cat([(ours[i, : len(t)] - t).abs() for i, t in enumerate(theirs)])
    check(
        f"bf16 compiled: vLLM log-probs of its greedy tokens within HF bf16's (mean < {BF16_MEAN_GAP}, "
        f"max < {BF16_MAX_GAP})",
        gaps.mean() < BF16_MEAN_GAP and gaps.max() < BF16_MAX_GAP,
        f"mean {gaps.mean():.3g} max {gaps.max():.3g}",
    )
    hf = generate(model, processor, messages, greedy)
    check(
        "bf16 compiled: first greedy token equal on every prompt",
        all(a.token_ids[:1] == b[:1] for a, b in zip(hf, sampled)),
        f"{[a.token_ids[:3] for a in hf]} vs {sampled}",
    )
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    with timed("sync_weights_bf16_compiled"):
        rollout.sync_weights(model.state_dict().items())
    after = rollout.generate(processor, messages, greedy)
    check("bf16 compiled: the push changed the greedy tokens", any(a.token_ids != b for a, b in zip(after, sampled)))


def part_actor(root: Path, tokens: int) -> None:
    from recipe.fire_vla.config import as_config, compose_config
    from recipe.fire_vla.engine.training.sft import target_ids
    from recipe.fire_vla.engine.workers.actor import ActorWorker
    from recipe.fire_vla.engine.workers.dist import rendezvous_file
    from recipe.fire_vla.engine.workers.roles import ActorRole

    path = build(root)
    cfg = as_config(
        compose_config(
            [
                f"run_dir={root / 'run'}",
                "trainer.device=cuda",
                "trainer.world_size=1",
                "rollout.backend=vllm",
                "rollout.gpu_memory_utilization=0.3",
                "rollout.enforce_eager=true",
                f"rollout.max_response_tokens={tokens}",
                "optim.lr=1e-3",
                "optim.warmup_ratio=0",
                f"model.max_pixels={PIXELS['max_pixels']}",
                f"model.min_pixels={PIXELS['min_pixels']}",
                "algorithm.loss_terms=[]",
            ]
        )
    )
    with timed("actor_init"):
        actor = ActorWorker(ActorRole.of(cfg), 0, 1, rendezvous_file(), path, total_steps=2, threads=4)
    messages, greedy = prompts(), Sampling(temperature=0.0, max_new_tokens=tokens)
    with timed("actor_first_rollout (vLLM init + sync + generate)"):
        before = actor.generate(messages, greedy, chunk=2)
    check(
        "actor rollout: one response per prompt, <= max tokens",
        len(before) == 4 and all(1 <= len(r.token_ids) <= tokens for r in before),
    )
    check("actor rollout: weights marked in sync", actor.vllm_stale is False)
    ids = target_ids(actor.processor.tokenizer, "keep lane. " + format_answer(np.ones((6, 2))))
    items = [
        {
            "messages": m,
            "response_ids": ids,
            "advantage": 1.0,
            "answer_mask": torch.zeros(len(ids), dtype=torch.bool),
            "routed": False,
            "group_id": g,
            "teacher_ids": None,
            "teacher_logprobs": None,
        }
        for g, m in enumerate(messages)
    ]
    with timed("actor_update"):
        metrics = actor.update(items, {"response_tokens": 4 * len(ids), "psd_tokens": 0}, micro_batch_size=4)
    check("actor update took a step", metrics["skipped_step"] == 0.0 and actor.vllm_stale, f"{metrics}")
    check("the engine slept through the update (CUDA sleep mode)", actor.vllm.asleep, "vLLM stayed awake")
    with timed("actor_second_rollout (sync + generate)"):
        after = actor.generate(messages, greedy, chunk=2)
    full = {k: v.full_tensor() if hasattr(v, "full_tensor") else v for k, v in actor.model.state_dict().items()}
    actor_head = full["lm_head.weight"].detach().to(torch.bfloat16).float().cpu()
    held = actor.vllm.llm.apply_model(lambda m: dict(m.named_parameters())[LM_HEAD].detach().float().cpu())[0]
    check(
        "vLLM lm_head == actor lm_head (bf16)",
        torch.equal(held, actor_head),
        f"max diff {(held - actor_head).abs().max():.3g}",
    )
    check(
        "greedy responses changed after the step",
        any(a.token_ids != b.token_ids for a, b in zip(before, after)),
        f"{[r.token_ids for r in after]}",
    )
    hf = generate(actor.model, actor.processor, messages, greedy)
    actor.model.reshard()
    agree = [a.token_ids == b.token_ids for a, b in zip(hf, after)]
    print(f"INFO bf16 greedy, HF (FSDP) vs vLLM equal for {sum(agree)}/4 prompts (bf16 ties may differ)", flush=True)


PARTS = {"engine": part_engine, "graphs": part_graphs, "actor": part_actor}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--part", choices=tuple(PARTS), required=True)
    parser.add_argument("--dir", default=os.environ.get("TMPDIR", "/tmp") + "/gpu_check_vllm")
    parser.add_argument("--tokens", type=int, default=24)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("FAIL cuda: no GPU visible")
        return 1
    import vllm

    print(f"INFO vllm {vllm.__version__} torch {torch.__version__} {torch.cuda.get_device_name()}", flush=True)
    root = Path(args.dir) / args.part
    root.mkdir(parents=True, exist_ok=True)
    with timed(f"part_{args.part}"):
        PARTS[args.part](root, args.tokens)
    print(f"{'PASS' if not FAILED else 'FAIL'} part {args.part}: {len(FAILED)} failed {FAILED}", flush=True)
    return len(FAILED)


if __name__ == "__main__":
    sys.exit(main())
