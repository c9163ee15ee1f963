"""Inputs of bench/gpu_check_verl.sh: the synthetic parquet and a tiny model that answers.

``python bench/gpu_check_verl_prep.py --out DIR [--device cuda] [--steps 300] [--lr 3e-3] [--rl-prompts 8]``
writes

* ``DIR/data``: a small synthetic dataset (records.jsonl, images, splits.json);
* ``DIR/parquet/{train,val}.parquet``: it, converted by ``recipe.fire_vla.data.to_verl``;
* ``DIR/model``: the tiny Qwen2.5-VL (head size 64, as vLLM needs) after ``--steps`` optimiser
  steps on one fixed answer after every training prompt (image + text), with bf16 rounding as
  verl's bf16 rollout computes (memorised in fp32, the answer came out garbled in bf16 and no
  sample parsed, before the image-normalisation fix of docs/verl.md, "Rollout weights"). A random model never
  writes ``<answer>``, and without parsed answers no group is routed and the PSD term is empty;
  the fixed answer scores differently against each prompt's future, so the lowest group is routed.

Prints one JSON line with the paths.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fire_plugin.trajectory import format_answer  # noqa: E402
from recipe.fire_vla.data import synthetic, to_verl  # noqa: E402
from recipe.fire_vla.data.prompts import student_context, text_corpus  # noqa: E402
from recipe.fire_vla.data.records import load_records  # noqa: E402
from recipe.fire_vla.data.splits import SplitManifest, round_prompts  # noqa: E402
from recipe.fire_vla.engine.models.model import chat_inputs  # noqa: E402
from recipe.fire_vla.engine.models.tiny_model import build_tiny_model  # noqa: E402

ANSWER = format_answer([[1.0, 0.0]] * 6)
PIXELS = {"max_pixels": 112 * 112, "min_pixels": 56 * 56}


def memorise(model, processor, samples, steps: int, device: str, lr: float = 3e-3) -> float:
    """``steps`` Adam steps (learning rate ``lr``) on ``ANSWER<|im_end|>`` after each sample's student prompt; the last loss."""
    conversations = [student_context(s) + [{"role": "assistant", "content": ANSWER}] for s in samples]
    inputs = chat_inputs(processor, conversations, add_generation_prompt=False)  # left-padded: answers end rows
    target = processor.tokenizer.encode(ANSWER + "<|im_end|>\n", add_special_tokens=False)
    inputs = {k: v.to(device) for k, v in inputs.items() if isinstance(v, torch.Tensor)}
    labels = torch.full_like(inputs["input_ids"], -100)
    labels[:, -len(target) :] = inputs["input_ids"][:, -len(target) :]
    model.to(device).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    # verl's rollout computes in bf16, whose rounding garbles an answer memorised in fp32. Each
    # linear layer's input and output are rounded to bf16 (the gradient passes straight through)
    # and the weights kept on bf16's grid: bf16 numerics at fp32 speed (autocast to bf16 is 15x
    # slower on a CPU without bf16 units).
    hooks = [
        hook
        for module in model.modules()
        if isinstance(module, torch.nn.Linear)
        for hook in (
            module.register_forward_pre_hook(lambda _, args: tuple(map(_bf16, args))),
            module.register_forward_hook(lambda _, args, out: _bf16(out)),
        )
    ]
    for _ in range(steps):
        loss = model(**inputs, labels=labels).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        with torch.no_grad():
            for param in model.parameters():
                param.copy_(_bf16(param))
    for hook in hooks:
        hook.remove()
    return float(loss.detach())


def _bf16(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.to(torch.bfloat16).to(tensor.dtype)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="cuda")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--rl-prompts", type=int, default=8, help="training prompts (train.parquet rows)")
    args = p.parse_args(argv)
    out = Path(args.out)
    synthetic.main(
        [
            f"data.root={out / 'data'}",
            "data.num_scenes=8",
            "data.samples_per_scene=4",
            "data.eval_scenes=1",
            "data.calib_scenes=1",
            "data.calib_samples=2",
            f"data.rl_prompts={args.rl_prompts}",
            "rounds=1",
            "trainer.seed=0",
        ]
    )
    counts = to_verl.convert(out / "data", out / "parquet", round_index=1, val_samples=4)
    records = {s.sample_id: s for s in load_records(str(out / "data/records.jsonl"))}
    manifest = SplitManifest.load(str(out / "data/splits.json"))
    train = [records[i] for i in round_prompts(manifest, 1, 1)]
    _, model, processor = build_tiny_model(
        out / "model",
        list(text_corpus(records.values())) + [ANSWER] * 8,
        vocab_size=512,
        hidden=256,
        heads=4,
        kv_heads=2,
        vision_hidden=128,
        return_objects=True,
        tie_word_embeddings=True,
        **PIXELS,
    )
    loss = memorise(model, processor, train, args.steps, args.device, lr=args.lr)
    model.to("cpu").save_pretrained(out / "model", safe_serialization=True)
    summary = {"parquet": str(out / "parquet"), "model": str(out / "model"), "loss": round(loss, 4), **counts}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
