"""GRPO update throughput, the recipe vs TRL's GRPOTrainer on identical work, plus a FIRE-VLA row.

    make bench-trl ARGS="--updates 6 --repeats 2"
    .venv-trl/bin/python bench/bench_vs_trl.py [--updates 6] [--repeats 2] [--run-dir DIR] [key=value ...]

``make bench-trl`` builds ``.venv-trl`` on first use (torch 2.13.0 CPU first, then the project with
its ``bench`` extra under constraints.txt, so both arms run on the same torch and transformers) and
runs this script in it. ``key=value`` are Hydra overrides of the recipe config (both arms read the
resulting settings, e.g. ``rollout.max_response_tokens=64``).

The work, the same for every arm: the demo base model (``preset=demo``: tiny Qwen2.5-VL, h192/4
layers) after the demo's SFT (8 epochs, the common initial checkpoint ``make demo`` trains: its
answers are mostly valid, so rewards spread and FIRE groups get routed), built by the project's
own pipeline (synthetic data, base model, SFT) under ``--run-dir`` on first use, ~2.5 min on two
free cores, and reused after (a run dir keeps its first SFT: use another one for ``sft.epochs=4``,
quicker, fewer valid answers). ``init_checkpoint=DIR`` starts both arms from that HF directory
instead, e.g. ``runs/default/sft/model`` after ``make demo``. Each update: 8 prompts x G=4 from the
synthetic RL split, in the GRPO job's seeded order (front image + ego history, the task's student
prompts), T=1.0, top-p 1, no top-k, <= 128 new tokens, beta 0 (no KL, no reference model), lr 2e-5,
AdamW as the recipe's optim config, fp32, one optimizer step per update.

Arms, alternated (TRL, GRPO, FIRE, TRL, GRPO, FIRE, ...; ``--repeats`` rounds), each in a fresh
process:

* ``trl``: ``trl.GRPOTrainer`` in one process (no vLLM), the prompts as a conversational dataset
  with an ``images`` column, ``fire_plugin.reward`` (the task's registered reward) as its reward
  function, micro-batches of ``trainer.micro_batch_size`` with gradient accumulation over the 32
  responses (one generate call of 32), dapo token-mean loss, group-scaled advantages, no
  gradient checkpointing and no bf16 autocast (the recipe runs fp32 without either on CPU).
* ``grpo``: the recipe's ``Trainer`` on its GRPO job (what ``python -m recipe.fire_vla
  algorithm=grpo`` runs), Ray workers included.
* ``fire``: the same prompts, order and start with FIRE-VLA (teacher = frozen copy of the start)
  and ``algorithm.route_quantile=1.0``: every group with >= half valid answers is routed to PSD.

Before training, the TRL arm checks that TRL's own tokenization of the first prompt gives the
recipe's token ids and pixel values (one error otherwise). ``--arms trl,grpo`` leaves out the FIRE
row; ``--run-dir`` defaults to /tmp/fire_bench_trl.

Per arm it prints the median over updates 2..N (the first includes warm-up) of seconds per
update and generated tokens per second (response tokens incl. EOS / update wall time), the range
over repeats, and the ratios per alternated pair with the worse one: recipe GRPO / TRL tokens/s
(goal >= 2.5) and FIRE / GRPO s/update (goal <= 1.15). Results also go to ``DIR/bench_vs_trl/summary.json``. Timings only mean something
on a machine nothing else is using.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

from arms import ROOT, alternate, arm_parser, chosen_arms, fresh_process, run_here, span, write_summary

sys.path.insert(0, str(ROOT))

ARMS = ("trl", "grpo", "fire")
LABELS = {"trl": "TRL GRPOTrainer", "grpo": "recipe GRPO", "fire": "recipe FIRE (all routed)"}


def bench_config(args, overrides, algorithm: str):
    from recipe.fire_vla.config import as_config, compose_config

    base = [
        f"run_dir={args.run_dir}",
        "preset=demo",
        f"algorithm={algorithm}",
        f"trainer.updates={args.updates}",
        "trainer.world_size=1",
        "trainer.save_every=0",
        "trainer.resume=never",
    ]
    if algorithm == "fire":
        base.append("algorithm.route_quantile=1.0")
    return as_config(compose_config([*base, *overrides]))


def grpo_job(cfg):
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import rl_job
    from recipe.fire_vla.tasks import make_task

    return rl_job(cfg, RunLayout(cfg.run_dir), make_task(cfg.task))


# ---- the recipe arms ---------------------------------------------------------------------------


def run_recipe(arm: str, args, overrides, out_dir: Path) -> dict:
    from recipe.fire_vla.engine.training.trainer import Trainer

    cfg = bench_config(args, overrides, "grpo" if arm == "grpo" else "fire")
    job = grpo_job(bench_config(args, overrides, "grpo"))
    # FIRE on the GRPO job's prompts, order and seeds; the teacher is frozen from the same start
    job = dataclasses.replace(
        job, name=f"bench/{arm}", out_dir=out_dir, teacher_path=job.init_path if arm == "fire" else None
    )
    Trainer(cfg, job).run()
    rows = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "update_s": [r["time_total_s"] for r in rows],
        "tokens": [r["response_tokens"] for r in rows],
        "valid": [r["valid_fraction"] for r in rows],
        "routed_groups": [r["routed_groups"] for r in rows],
    }


# ---- the TRL arm -------------------------------------------------------------------------------


def trl_dataset(job, cfg):
    """``(dataset, first sample)``: the GRPO job's prompts in its update order, as TRL reads a VLM
    dataset: conversational ``prompt`` with image placeholders, the PIL images in ``images``, the
    ground truth in ``future``."""
    from datasets import Dataset
    from PIL import Image

    from recipe.fire_vla.engine.training.trainer import update_order

    P = cfg.trainer.prompts_per_update
    order = update_order(len(job.samples), P, cfg.trainer.updates, job.shuffle_seed).reshape(-1)
    rows = []
    for i in order:
        sample = job.samples[i]
        prompt, images = [], []
        for message in job.task.student_context(sample):
            content = message["content"]
            if not isinstance(content, str):
                parts = []
                for part in content:
                    if part.get("type") == "image":
                        image = part["image"]
                        if not isinstance(image, Image.Image):
                            with Image.open(image) as im:
                                image = im.convert("RGB")
                        images.append(image)
                        parts.append({"type": "image"})
                    else:
                        parts.append(part)
                content = parts
            prompt.append({"role": message["role"], "content": content})
        rows.append({"prompt": prompt, "images": images, "future": sample.future.tolist()})
    return Dataset.from_list(rows), job.samples[order[0]]


def check_same_inputs(trainer, processor, row: dict, messages: list) -> None:
    """The first prompt as TRL tokenizes it (its own path) must be the recipe's, token for token
    and pixel for pixel: otherwise the arms would not be doing the same work."""
    import numpy as np
    from trl.data_utils import prepare_multimodal_messages

    from recipe.fire_vla.engine.models.model import chat_inputs

    ids, _, fields = trainer._tokenize_prompts([prepare_multimodal_messages(row["prompt"], images=row["images"])])
    ref = chat_inputs(processor, [messages])
    same_ids = list(ids[0]) == ref["input_ids"][0].tolist()
    same_pixels = np.array_equal(np.asarray(fields.get("pixel_values")), ref["pixel_values"].numpy())
    if not (same_ids and same_pixels):
        raise RuntimeError(
            f"TRL arm: the first prompt differs from the recipe's (token ids equal: {same_ids}, "
            f"pixel values equal: {same_pixels})"
        )


def run_trl(args, overrides, out_dir: Path) -> dict:
    import torch
    import trl
    from transformers import TrainerCallback
    from trl import GRPOConfig, GRPOTrainer

    from fire_plugin.reward import REWARDS
    from recipe.fire_vla.engine.models.model import load_model_and_processor
    from recipe.fire_vla.engine.sampling.sequences import vision_token_ids

    cfg = bench_config(args, overrides, "grpo")
    job = grpo_job(cfg)
    P, G = cfg.trainer.prompts_per_update, cfg.algorithm.group_size
    micro = cfg.trainer.micro_batch_size
    if (P * G) % micro:
        raise ValueError(f"trainer.micro_batch_size={micro} must divide the {P * G} responses of an update")
    roll, optim, alg = cfg.rollout, cfg.optim, cfg.algorithm
    model, processor = load_model_and_processor(
        job.init_path, dtype=torch.float32, max_pixels=cfg.model.max_pixels, min_pixels=cfg.model.min_pixels
    )
    score_fn = REWARDS.get(job.task.reward)
    log = {"tokens": [], "valid": []}

    def fire_reward(prompts, completions, completion_ids, future, **kwargs):
        texts = [c[-1]["content"] if isinstance(c, list) else c for c in completions]
        outs = [score_fn(cfg.task.reward, text, gt) for text, gt in zip(texts, future)]
        log["tokens"].append(sum(len(ids) for ids in completion_ids))  # up to and incl. the first EOS
        log["valid"].append(sum(bool(o["valid"]) for o in outs) / len(outs))
        return [float(o["score"]) for o in outs]

    class StepClock(TrainerCallback):
        def on_train_begin(self, *a, **k):
            self.marks = [time.perf_counter()]

        def on_step_end(self, *a, **k):
            self.marks.append(time.perf_counter())

    config = GRPOConfig(
        output_dir=str(out_dir),
        per_device_train_batch_size=micro,
        gradient_accumulation_steps=P * G // micro,
        num_generations=G,
        max_completion_length=roll.max_response_tokens,
        temperature=roll.temperature,
        top_p=roll.top_p,
        top_k=0,
        beta=alg.kl_coef,
        epsilon=alg.clip_ratio,
        loss_type="dapo",
        scale_rewards="group",
        learning_rate=optim.lr,
        weight_decay=optim.weight_decay,
        adam_beta1=optim.betas[0],
        adam_beta2=optim.betas[1],
        max_grad_norm=optim.grad_clip,
        lr_scheduler_type="constant",
        warmup_steps=0,
        max_steps=cfg.trainer.updates,
        shuffle_dataset=False,
        seed=cfg.trainer.seed,
        use_cpu=cfg.trainer.device != "cuda",
        bf16=False,
        activation_checkpointing=False,
        report_to="none",
        save_strategy="no",
        logging_steps=1,
        dataloader_num_workers=0,
        generation_kwargs={"suppress_tokens": vision_token_ids(processor.tokenizer)},
    )
    clock = StepClock()
    dataset, first = trl_dataset(job, cfg)
    trainer = GRPOTrainer(
        model=model,
        reward_funcs=fire_reward,
        args=config,
        train_dataset=dataset,
        processing_class=processor,
        callbacks=[clock],
    )
    check_same_inputs(trainer, processor, dataset[0], job.task.student_context(first))
    trainer.train()
    marks = clock.marks
    return {
        "update_s": [b - a for a, b in zip(marks, marks[1:])],
        "tokens": log["tokens"],
        "valid": log["valid"],
        "trl_version": trl.__version__,
    }


# ---- the driver --------------------------------------------------------------------------------


def run_arm(arm: str, repeat: int, args, overrides) -> dict:
    """One arm in a fresh process, its result checked for every timed update."""
    out = Path(args.run_dir) / "bench_vs_trl" / f"{arm}-r{repeat}"
    argv = ["--arm", arm, "--updates", str(args.updates), "--run-dir", args.run_dir, *overrides]
    result = fresh_process(__file__, out, f"repeat {repeat + 1}/{args.repeats}: {LABELS[arm]}", argv)
    if len(result["update_s"]) != args.updates or len(result["tokens"]) != args.updates:
        raise RuntimeError(
            f"{arm}: expected {args.updates} timed updates and token counts, got "
            f"{len(result['update_s'])} and {len(result['tokens'])} ({out / 'result.json'})"
        )
    return result


def summarise(result: dict) -> dict:
    """Medians over updates 2..N: s/update, generated tokens/s, tokens/update, valid fraction."""
    secs, toks = result["update_s"][1:], result["tokens"][1:]
    return {
        "s_per_update": statistics.median(secs),
        "tokens_per_s": statistics.median(t / s for t, s in zip(toks, secs)),
        "tokens_per_update": statistics.median(toks),
        "valid": statistics.fmean(result["valid"][1:]),
    }


def prepare_start(cfg) -> str:
    """Build (once per run dir) what both arms start from; returns a line saying what it is."""
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import prepare_data, run_sft_stage
    from recipe.fire_vla.tasks import make_task

    layout, task = RunLayout(cfg.run_dir), make_task(cfg.task)
    if cfg.init_checkpoint:
        prepare_data(cfg, layout, task)
        return f"init_checkpoint {cfg.init_checkpoint}"
    done = run_sft_stage(cfg, layout, task)  # data + base model + SFT; skipped when sft/done.json exists
    check = done["held_out_t0.8"]
    return (
        f"SFT checkpoint {layout.sft / 'model'} ({done['steps']} steps, held-out format validity at "
        f"T=0.8: {check['valid_fraction']:.2f} of {check['n']})"
    )


def report(runs: dict, args, cfg, trl_version: str, start: str) -> dict:
    per_arm = {arm: [summarise(r) for r in results] for arm, results in runs.items()}
    roll, d = cfg.rollout, cfg.trainer
    print(
        f"\nwork: {d.prompts_per_update} prompts x G={cfg.algorithm.group_size} per update, "
        f"T={roll.temperature}, no top-k, <= {roll.max_response_tokens} new tokens, "
        f"beta {cfg.algorithm.kl_coef}, lr {cfg.optim.lr}, {args.updates} updates "
        f"(median of updates 2-{args.updates}), {args.repeats} repeat(s), arms alternated\n"
        f"start: {start}\nmedian [range over repeats]:"
    )
    print(f"{'arm':<30}{'s/update':>22}{'gen tok/s':>28}{'tok/update':>12}{'valid':>7}")
    for arm, rows in per_arm.items():
        label = f"{LABELS[arm]} {trl_version}" if arm == "trl" else LABELS[arm]
        print(
            f"{label:<30}{span([r['s_per_update'] for r in rows]):>22}"
            f"{span([r['tokens_per_s'] for r in rows]):>28}"
            f"{statistics.median(r['tokens_per_update'] for r in rows):>12.0f}"
            f"{statistics.fmean(r['valid'] for r in rows):>7.2f}"
        )
    # one ratio per alternated pair (repeat r of each arm), and the worse of them: the claim
    ratios, pairs = {}, range(args.repeats)
    if "trl" in per_arm and "grpo" in per_arm:
        each = [per_arm["grpo"][r]["tokens_per_s"] / per_arm["trl"][r]["tokens_per_s"] for r in pairs]
        ratios["grpo_vs_trl_tokens_per_s"] = min(each)
        ratios["grpo_vs_trl_tokens_per_s_pairs"] = each
        print(
            f"GRPO, recipe / TRL tokens/s: {ratios['grpo_vs_trl_tokens_per_s']:.2f}x, the worse pair "
            f"(goal >= 2.5; pairs {', '.join(f'{x:.2f}x' for x in each)})"
        )
    if "fire" in per_arm and "grpo" in per_arm:
        each = [per_arm["fire"][r]["s_per_update"] / per_arm["grpo"][r]["s_per_update"] for r in pairs]
        ratios["fire_vs_grpo_s_per_update"] = max(each)
        ratios["fire_vs_grpo_s_per_update_pairs"] = each
        routed = [statistics.fmean(r["routed_groups"][1:]) for r in runs["fire"]]
        print(
            f"FIRE / GRPO s/update (recipe, same run): {ratios['fire_vs_grpo_s_per_update']:.2f}x, the worse "
            f"pair (goal <= 1.15; pairs {', '.join(f'{x:.2f}x' for x in each)}); routed groups/update "
            f"{statistics.fmean(routed):.1f} of {cfg.trainer.prompts_per_update}"
        )
    return {"start": start, "per_arm": per_arm, "ratios": ratios, "runs": runs, "trl_version": trl_version}


def main() -> None:
    parser = arm_parser(__doc__.splitlines()[0], ARMS, "/tmp/fire_bench_trl")
    parser.add_argument("--updates", type=int, default=6)
    args, overrides = parser.parse_known_args()
    if args.updates < 2:
        parser.error("--updates must be >= 2 (the first update includes warm-up and is not timed)")

    def run(arm: str, out: Path) -> dict:
        return run_trl(args, overrides, out) if arm == "trl" else run_recipe(arm, args, overrides, out)

    if run_here(args, run):
        return
    arms = chosen_arms(parser, args, ARMS, "bench-trl")
    cfg = bench_config(args, overrides, "grpo")
    start = prepare_start(cfg)
    runs = alternate(arms, args.repeats, lambda arm, repeat: run_arm(arm, repeat, args, overrides))
    trl_version = runs["trl"][0].get("trl_version", "") if "trl" in runs else ""
    write_summary(Path(args.run_dir) / "bench_vs_trl" / "summary.json", report(runs, args, cfg, trl_version, start))


if __name__ == "__main__":
    main()
