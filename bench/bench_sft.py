"""SFT throughput, the recipe's SFT stage vs TRL's SFTTrainer on identical work.

    make bench-sft ARGS="--repeats 2"
    .venv-trl/bin/python bench/bench_sft.py [--repeats 2] [--run-dir DIR] [key=value ...]

``make bench-sft`` runs this script in ``.venv-trl`` (built by ``make bench-trl`` on first use:
both arms on the same torch and transformers). ``key=value`` are Hydra overrides of the recipe
config, read by both arms (e.g. ``sft.epochs=2`` for a quicker look).

The work, the same for both arms: the demo's base model (``preset=demo``: tiny random Qwen2.5-VL,
h192/4 layers, built by the project's pipeline under ``--run-dir`` on first use, with the synthetic
data) trained on the demo's SFT split (336 samples: front image + ego history, the task's student
prompt, its SFT target ending in ``<|im_end|>``), ``sft.epochs`` epochs of shuffled batches of
``sft.batch_size`` (the recipe's seeded batches, which TRL reads in that order: the same samples
at every step), AdamW at ``sft.lr`` with the recipe's optim weight decay, grad-norm clip
``optim.grad_clip``, the recipe's schedule (5% linear warm-up, cosine; the same LambdaLR object
given to both; AdamW fused, as the recipe and HF's default ``optim``), fp32, CPU, loss on the target tokens only (token mean over the batch). Then each
arm's model answers the 32 held-out calibration prompts at T=0.8 (the recipe's own
``format_validity``, the same seed): held-out format validity.

Arms, alternated (TRL, recipe, TRL, recipe, ...; ``--repeats`` rounds), each in a fresh process:

* ``trl``: ``trl.SFTTrainer`` on a prompt-completion dataset (the prompt as the recipe's chat
  template renders it, the target text plus ``<|im_end|>`` as the completion, the PIL image in
  ``images``), ``completion_only_loss=True``, no truncation, no gradient checkpointing (TRL's
  default is on; the recipe runs without it), no bf16, no packing, ``dataloader_num_workers=0``.
  Before training it checks that TRL's collator gives the recipe's tokens and pixels for the first
  batch (one error otherwise).
* ``recipe``: :func:`recipe.fire_vla.engine.training.sft.run_sft`, what ``python -m
  recipe.fire_vla stage=sft`` runs.

Per arm it prints the median over steps 3..N of the step time (step end to step end: data,
forward, backward, update) and of tokens/s (the batch's prompt + target tokens, padding
excluded, over that step's time), the final training loss (the mean over the last epoch's steps,
and the last step's), the held-out validity, the range over repeats, and the recipe / TRL
tokens/s ratio per alternated pair with the worse one (goal >= 1.5). Results also go to
``DIR/bench_sft/summary.json``. Timings only mean something on a machine nothing else is using.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

from arms import ROOT, alternate, arm_parser, chosen_arms, fresh_process, run_here, span, write_summary

sys.path.insert(0, str(ROOT))

ARMS = ("trl", "recipe")
LABELS = {"trl": "TRL SFTTrainer", "recipe": "recipe SFT"}
SKIP = 2  # steps left out of the medians (the first include warm-up)


def bench_config(args, overrides):
    from recipe.fire_vla.config import as_config, compose_config

    return as_config(compose_config([f"run_dir={args.run_dir}", "preset=demo", "stage=sft", *overrides]))


def sft_work(cfg):
    """``(task, base model dir, train samples, held-out samples)``: the SFT stage's own inputs."""
    from recipe.fire_vla.layout import RunLayout
    from recipe.fire_vla.pipeline import prepare_base_model, prepare_data
    from recipe.fire_vla.tasks import make_task

    layout, task = RunLayout(cfg.run_dir), make_task(cfg.task)
    records, manifest = prepare_data(cfg, layout, task)
    base = prepare_base_model(cfg, layout, task, records)
    train = [records[i] for i in manifest.samples("sft_train")]
    held_out = [records[i] for i in manifest.samples("calibration")]
    return task, base, train, held_out


def epoch_loss(losses: list, steps_per_epoch: int) -> float:
    return statistics.fmean(losses[-steps_per_epoch:])


# ---- the recipe arm ----------------------------------------------------------------------------


def run_recipe(args, overrides, out_dir: Path) -> dict:
    from recipe.fire_vla.engine.training.sft import run_sft

    cfg = bench_config(args, overrides)
    task, base, train, held_out = sft_work(cfg)
    done = run_sft(cfg, task, base, out_dir, train, held_out)
    rows = [json.loads(line) for line in (out_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "step_s": [r["time_s"] for r in rows],
        "tokens": [r["tokens"] for r in rows],
        "loss": [r["loss"] for r in rows],
        "valid": done["held_out_t0.8"]["valid_fraction"],
        "n_eval": done["held_out_t0.8"]["n"],
        "steps_per_epoch": math.ceil(len(train) / cfg.sft.batch_size),
    }


# ---- the TRL arm -------------------------------------------------------------------------------


def trl_dataset(task, processor, samples):
    """The SFT split as TRL reads a VLM prompt-completion dataset: the rendered prompt (the
    recipe's chat template, image placeholder included), the target text plus ``<|im_end|>``."""
    from datasets import Dataset
    from PIL import Image

    from recipe.fire_vla.engine.models.model import chat_inputs

    rows = []
    for s in samples:
        messages = task.student_context(s)
        (prompt,) = chat_inputs(processor, [messages], return_texts=True)["texts"]
        images = []
        for m in messages:
            for part in m["content"] if not isinstance(m["content"], str) else []:
                if part.get("type") == "image":
                    image = part["image"]
                    if not isinstance(image, Image.Image):
                        with Image.open(image) as im:
                            image = im.convert("RGB")
                    images.append(image)
        rows.append({"prompt": prompt, "completion": task.sft_target(s) + "<|im_end|>", "images": images})
    return Dataset.from_list(rows)


def check_same_inputs(collator, processor, task, dataset, samples) -> None:
    """TRL's collated first batch must hold the recipe's tokens (prompt + target, per row, padding
    dropped), its loss tokens and its pixels: otherwise the arms would not do the same work."""
    import torch

    from fire_plugin.privileged import forbidden_content
    from recipe.fire_vla.engine.sampling.sequences import teacher_forced_batch
    from recipe.fire_vla.engine.training.sft import target_ids

    n = min(4, len(samples))
    trl = collator([dataset[i] for i in range(n)])
    ref = teacher_forced_batch(
        processor,
        [task.student_context(s) for s in samples[:n]],
        [target_ids(processor.tokenizer, task.sft_target(s)) for s in samples[:n]],
        forbidden=[forbidden_content(s.future) for s in samples[:n]],
    )
    p = ref["prompt_len"]
    for row in range(n):
        ours = ref["input_ids"][row][ref["attention_mask"][row].bool()].tolist()
        theirs = trl["input_ids"][row][trl["attention_mask"][row].bool()].tolist()
        our_loss = ref["response_ids"][row][ref["response_mask"][row].bool()].tolist()
        their_loss = trl["input_ids"][row][trl["labels"][row] != -100].tolist()
        if ours != theirs or our_loss != their_loss:
            raise RuntimeError(
                f"TRL arm: row {row} of the first batch differs from the recipe's (tokens equal: "
                f"{ours == theirs}, loss tokens equal: {our_loss == their_loss}; prompt width {p})"
            )
    if not torch.equal(trl["pixel_values"], ref["pixel_values"]):
        raise RuntimeError("TRL arm: the first batch's pixel values differ from the recipe's")


def run_trl(args, overrides, out_dir: Path) -> dict:
    import torch
    import trl
    from transformers import TrainerCallback
    from trl import SFTConfig, SFTTrainer

    from fire_plugin.reward import REWARDS
    from recipe.fire_vla.engine.models.model import load_model_and_processor
    from recipe.fire_vla.engine.training.schedule import lr_lambda
    from recipe.fire_vla.engine.training.sft import SFT_WARMUP_RATIO, format_validity, sft_batches

    cfg = bench_config(args, overrides)
    task, base, train, held_out = sft_work(cfg)
    sft = cfg.sft
    torch.manual_seed(cfg.trainer.seed)
    model, processor = load_model_and_processor(
        base, dtype=torch.float32, max_pixels=cfg.model.max_pixels, min_pixels=cfg.model.min_pixels
    )
    steps_per_epoch = math.ceil(len(train) / sft.batch_size)
    total = sft.max_steps or sft.epochs * steps_per_epoch
    optimizer = torch.optim.AdamW(model.parameters(), lr=sft.lr, weight_decay=cfg.optim.weight_decay, fused=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(total, SFT_WARMUP_RATIO, "cosine"))
    # the recipe's batches, in its order: TRL reads them one after the other (a sequential sampler)
    order = sft_batches(len(train), sft.batch_size, total, cfg.trainer.seed).reshape(-1)
    dataset = trl_dataset(task, processor, [train[i] for i in order])

    class StepClock(TrainerCallback):
        def on_train_begin(self, *a, **k):
            self.marks = [time.perf_counter()]

        def on_step_end(self, *a, **k):
            self.marks.append(time.perf_counter())

    config = SFTConfig(
        output_dir=str(out_dir),
        per_device_train_batch_size=sft.batch_size,
        gradient_accumulation_steps=1,
        max_steps=total,
        learning_rate=sft.lr,
        weight_decay=cfg.optim.weight_decay,
        max_grad_norm=cfg.optim.grad_clip,
        completion_only_loss=True,
        max_length=None,
        packing=False,
        seed=cfg.trainer.seed,
        use_cpu=True,
        bf16=False,
        gradient_checkpointing=False,
        report_to="none",
        save_strategy="no",
        logging_steps=1,
        dataloader_num_workers=0,
    )

    class InOrder(SFTTrainer):
        def _get_train_sampler(self, train_dataset=None):
            return torch.utils.data.SequentialSampler(train_dataset or self.train_dataset)

    clock = StepClock()
    trainer = InOrder(
        model=model,
        args=config,
        train_dataset=dataset,
        processing_class=processor,
        optimizers=(optimizer, scheduler),
        callbacks=[clock],
    )
    check_same_inputs(trainer.data_collator, processor, task, dataset, [train[i] for i in order])
    # tokens per step: TRL's own count (the batch's attention mask), read from its log
    trainer.train()
    logs = [r for r in trainer.state.log_history if "loss" in r and "num_tokens" in r]
    seen = [r["num_tokens"] for r in logs]
    n_eval = min(len(held_out), sft.eval_samples)
    check = format_validity(
        model,
        processor,
        [task.student_context(s) for s in held_out[:n_eval]],
        [s.future for s in held_out[:n_eval]],
        temperature=cfg.rollout.eval_group_temperature,
        max_new_tokens=cfg.rollout.max_response_tokens,
        seed=cfg.trainer.seed,
        score_fn=REWARDS.get(task.reward),
    )
    marks = clock.marks
    return {
        "step_s": [b - a for a, b in zip(marks, marks[1:])],
        "tokens": [int(b - a) for a, b in zip([0, *seen], seen)],
        "loss": [r["loss"] for r in logs],
        "valid": check["valid_fraction"],
        "n_eval": check["n"],
        "steps_per_epoch": steps_per_epoch,
        "trl_version": trl.__version__,
    }


# ---- the driver --------------------------------------------------------------------------------


def run_arm(arm: str, repeat: int, args, overrides) -> dict:
    """One arm in a fresh process, its result checked for a full set of timed steps."""
    out = Path(args.run_dir) / "bench_sft" / f"{arm}-r{repeat}"
    title = f"repeat {repeat + 1}/{args.repeats}: {LABELS[arm]}"
    result = fresh_process(__file__, out, title, ["--arm", arm, "--run-dir", args.run_dir, *overrides])
    n = len(result["step_s"])
    if n <= SKIP or len(result["tokens"]) != n or len(result["loss"]) != n:
        raise RuntimeError(
            f"{arm}: expected more than {SKIP} timed steps with one token count and loss each, got "
            f"{n}, {len(result['tokens'])} and {len(result['loss'])} ({out / 'result.json'})"
        )
    return result


def summarise(result: dict) -> dict:
    secs, toks = result["step_s"][SKIP:], result["tokens"][SKIP:]
    return {
        "s_per_step": statistics.median(secs),
        "tokens_per_s": statistics.median(t / s for t, s in zip(toks, secs)),
        "tokens_per_step": statistics.median(toks),
        "final_loss_epoch": epoch_loss(result["loss"], result["steps_per_epoch"]),
        "final_loss_step": result["loss"][-1],
        "valid": result["valid"],
        "steps": len(result["step_s"]),
        "wall_s": sum(result["step_s"]),
    }


def report(runs: dict, args, cfg, trl_version: str) -> dict:
    per_arm = {arm: [summarise(r) for r in results] for arm, results in runs.items()}
    s = cfg.sft
    any_run = next(iter(runs.values()))[0]
    print(
        f"\nwork: {per_arm[next(iter(per_arm))][0]['steps']} steps ({s.epochs} epochs x "
        f"{any_run['steps_per_epoch']} batches of {s.batch_size}), lr {s.lr:g}, 5% warm-up + cosine, "
        f"fp32, loss on targets only; held-out validity: {any_run['n_eval']} prompts at "
        f"T={cfg.rollout.eval_group_temperature}; {args.repeats} repeat(s), arms alternated\n"
        f"median over steps {SKIP + 1}..N [range over repeats]:"
    )
    print(
        f"{'arm':<24}{'s/step':>24}{'tokens/s':>26}{'tok/step':>10}{'loss, last epoch':>26}"
        f"{'last step':>11}{'valid':>7}{'train s':>9}"
    )
    for arm, rows in per_arm.items():
        label = f"{LABELS[arm]} {trl_version}" if arm == "trl" else LABELS[arm]
        print(
            f"{label:<24}{span([r['s_per_step'] for r in rows], 3):>24}"
            f"{span([r['tokens_per_s'] for r in rows], 0):>26}"
            f"{statistics.median(r['tokens_per_step'] for r in rows):>10.0f}"
            f"{span([r['final_loss_epoch'] for r in rows], 4):>26}"
            f"{statistics.median(r['final_loss_step'] for r in rows):>11.4f}"
            f"{statistics.median(r['valid'] for r in rows):>7.2f}"
            f"{statistics.median(r['wall_s'] for r in rows):>9.0f}"
        )
    ratios = {}
    if "trl" in per_arm and "recipe" in per_arm:
        each = [per_arm["recipe"][r]["tokens_per_s"] / per_arm["trl"][r]["tokens_per_s"] for r in range(args.repeats)]
        ratios = {"recipe_vs_trl_tokens_per_s": min(each), "recipe_vs_trl_tokens_per_s_pairs": each}
        print(
            f"SFT, recipe / TRL tokens/s: {min(each):.2f}x, the worse pair (goal >= 1.5; pairs "
            f"{', '.join(f'{x:.2f}x' for x in each)})"
        )
    return {"per_arm": per_arm, "ratios": ratios, "runs": runs, "trl_version": trl_version}


def main() -> None:
    parser = arm_parser(__doc__.splitlines()[0], ARMS, "/tmp/fire_bench_sft")
    args, overrides = parser.parse_known_args()
    if run_here(args, lambda arm, out: (run_trl if arm == "trl" else run_recipe)(args, overrides, out)):
        return
    arms = chosen_arms(parser, args, ARMS, "bench-sft")
    cfg = bench_config(args, overrides)
    sft_work(cfg)  # data and base model, once, before the arms
    runs = alternate(arms, args.repeats, lambda arm, repeat: run_arm(arm, repeat, args, overrides))
    trl_version = runs["trl"][0].get("trl_version", "") if "trl" in runs else ""
    write_summary(Path(args.run_dir) / "bench_sft" / "summary.json", report(runs, args, cfg, trl_version))


if __name__ == "__main__":
    main()
