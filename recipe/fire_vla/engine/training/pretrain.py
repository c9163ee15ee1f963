"""``stage=pretrain``: turn the random tiny Qwen2.5-VL into a base that reads its context (issue 45).

A from-scratch model trained a few hundred SFT steps has no copy ("induction") head, so a frozen
teacher cannot read the true future in its ``<priv>`` block (docs/results.md, "Can the tiny model
learn to read its privileged context?"). A real 3B VLM reads natively; this stage gives the tiny
base the same skill before any driving is taught, in two phases:

1. **induction**: sequences of segments of distinct random tokens from a small vocabulary, each
   segment repeated once, standard next-token loss at a high constant learning rate. The loss on a
   segment's second copy sits near the unigram level for a long plateau, then drops abruptly when
   the copy head forms; the phase ends when a held-out batch's second-copy loss is at most
   ``pretrain.induction_target``.
2. **reading**: the tasks' own prompts (driving and reaching, text only) with a ``<priv>`` block of
   waypoints, then an assistant turn of a reasoning sentence (another sample's, or random task
   words) and ``<answer>`` with the same waypoints; the loss is on the answer. Half the blocks hold
   random waypoints, so only copying lowers it. The phase ends when the reading check passes.

The reading check (:func:`reading_check`): held-out samples of both tasks in the teacher's own
format (prompt, ``<priv>`` the true future, then the true reasoning sentence and answer); the mean
teacher-forced NLL of the answer tokens must be at most ``pretrain.reading_target`` nats/token.

The tokenizer is trained once on a fixed corpus of both tasks' text (``pretrain.seed``'s scenes),
so the result serves either task. Every step's data come from ``(seed, step)`` alone, so a resumed
run sees what an uninterrupted one would. Checkpoints (model, optimizer, phase) are written
atomically every ``pretrain.save_every`` steps under ``RUN/pretrain/checkpoints``; a rerun resumes
from the newest intact one. The result is ``RUN/pretrain/model``, a standard HF directory with its
card (what trained it, steps, tokens, time, the final reading metrics).
"""

from __future__ import annotations

import json
import pickle
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from fire_plugin.trajectory import OPEN_TAG, format_answer

from ...config import JobConfig
from ...files import atomic_dir, atomic_write_json, read_json
from ...saved_config import resume_differences, save_config
from ..models.model import load_model_and_processor
from ..sampling.sequences import response_logits, teacher_forced_batch
from .schedule import derive_seed
from .tracking import MetricsLog

PHASES = ("induction", "reading")
#: the induction phase's token pool starts here: ordinary BPE tokens of the tiny vocabulary,
#: past the byte alphabet's 256 and the special tokens
INDUCTION_FIRST_ID = 300
SEGMENT_LENGTHS = (10, 30)  # distinct tokens per segment, inclusive
GAP_WORDS = (4, 20)  # random task words in a reading example's reasoning gap, inclusive


# ---- the data ---------------------------------------------------------------------------------


def induction_batch(rng: np.random.Generator, batch: int, length: int, pool: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ids [batch, length], second [batch, length])``: each row is segments of 10-30 distinct
    tokens of ``pool`` ids, each followed by its copy, cut to ``length``; ``second`` marks the
    tokens of a copy after its first one (those a copy head can predict)."""
    ids = np.zeros((batch, length), dtype=np.int64)
    second = np.zeros((batch, length), dtype=bool)
    for row in range(batch):
        pos = 0
        while pos < length:
            n = int(rng.integers(SEGMENT_LENGTHS[0], min(SEGMENT_LENGTHS[1], pool) + 1))
            seg = rng.choice(pool, n, replace=False) + INDUCTION_FIRST_ID
            block = np.concatenate([seg, seg])[: length - pos]
            ids[row, pos : pos + len(block)] = block
            second[row, pos + n + 1 : pos + len(block)] = True
            pos += len(block)
    return torch.from_numpy(ids), torch.from_numpy(second)


@dataclass(frozen=True)
class Corpus:
    """The tasks' samples the reading phase and its check draw from: ``(task, samples)`` pairs."""

    tasks: tuple

    @classmethod
    def generate(cls, scenes: int, seed: int) -> Corpus:
        from ...data.synthetic import generate_scenes
        from ...tasks import make_task
        from ...tasks.reaching import ReachingConfig
        from ...tasks.reaching import scene_samples as reaching_scenes

        driving = make_task({"name": "driving"})
        reaching = make_task({"name": "reaching", "reward": "reaching_3d", "num_points": 8, "dim": 3})
        reach = [s for i in range(scenes) for s in reaching_scenes(i, seed, ReachingConfig())]
        return cls(((driving, generate_scenes(scenes, seed)), (reaching, reach)))

    def texts(self):
        """The tokenizer's corpus: each sample's prompt, ``<priv>`` line and SFT target."""
        for task, samples in self.tasks:
            yield from task.text_corpus(samples, include_privileged=True)

    def words(self) -> list[str]:
        """The words of the tasks' texts (a reading example's random reasoning gap draws from them)."""
        return sorted({w for text in self.texts() for w in text.split() if w.isalpha()})


def text_teacher_messages(task, sample, future) -> list[dict]:
    """The teacher's c^T without the image: the task's prompt text with ``<priv>future</priv>``."""
    from fire_plugin.privileged import teacher_messages

    student = task.student_context(sample)
    text_only = [{**m, "content": [p for p in m["content"] if p.get("type") != "image"]} for m in student]
    return teacher_messages(text_only, future)


def _random_future(rng: np.random.Generator, like: np.ndarray) -> np.ndarray:
    """Waypoints of ``like``'s shape and scale, in random order of magnitude and sign."""
    scale = np.maximum(np.abs(like).max(axis=0), 0.05)
    return np.round(rng.uniform(-1.0, 1.0, like.shape) * scale * rng.uniform(0.5, 2.0), 2)


def reading_examples(rng: np.random.Generator, corpus: Corpus, words: list[str], n: int) -> tuple[list, list]:
    """``n`` training examples ``(messages, target text)``: a sample's prompt + ``<priv>W</priv>``, then
    a reasoning gap and ``<answer>W</answer>``. ``W`` is the sample's future or (half the time) random
    waypoints of its shape; the gap is another sample's reasoning sentence or 4-20 random task words."""
    from ...data.prompts import reasoning_text as driving_reasoning
    from ...tasks.reaching import reasoning_text as reaching_reasoning

    messages, targets = [], []
    for _ in range(n):
        task, samples = corpus.tasks[int(rng.integers(len(corpus.tasks)))]
        sample = samples[int(rng.integers(len(samples)))]
        future = np.asarray(sample.future, dtype=np.float64)
        if rng.random() < 0.5:
            future = _random_future(rng, future)
        if rng.random() < 0.5:
            other = samples[int(rng.integers(len(samples)))]
            gap = (driving_reasoning if task.name == "driving" else reaching_reasoning)(other)
        else:
            gap = " ".join(rng.choice(words, int(rng.integers(GAP_WORDS[0], GAP_WORDS[1] + 1)))).capitalize() + "."
        messages.append(text_teacher_messages(task, sample, future))
        targets.append(gap + "\n" + format_answer(future, decimals=2))
    return messages, targets


def check_examples(corpus: Corpus, n: int) -> tuple[list, list]:
    """The reading check's held-out examples: the first ``n`` samples, alternating tasks, each in the
    teacher's own format with its true future, reasoning sentence and answer (``task.sft_target``)."""
    messages, targets = [], []
    for k in range(n):
        task, samples = corpus.tasks[k % len(corpus.tasks)]
        sample = samples[k // len(corpus.tasks)]
        messages.append(text_teacher_messages(task, sample, sample.future))
        targets.append(task.sft_target(sample))
    return messages, targets


def _target_ids(tokenizer, text: str) -> list[int]:
    return tokenizer.encode(text, add_special_tokens=False) + [tokenizer.convert_tokens_to_ids("<|im_end|>")]


def answer_nll(model, processor, messages: list, targets: list) -> torch.Tensor:
    """Per-example mean NLL ``[B]`` (nats/token) of the answer tokens (after ``<answer>``, the close tag
    and the end of turn included) of ``targets`` after the privileged ``messages``."""
    tok = processor.tokenizer
    batch = teacher_forced_batch(processor, messages, [_target_ids(tok, t) for t in targets], privileged=True)
    logits = response_logits(model, batch).float()
    ids, mask = batch["response_ids"], batch["response_mask"].bool()
    open_id = tok.convert_tokens_to_ids(OPEN_TAG)
    after_open = torch.cumsum((ids == open_id).long(), dim=1) > 0
    answer = mask & after_open & (ids != open_id)
    nll = torch.nn.functional.cross_entropy(logits.transpose(1, 2), ids, reduction="none")
    return (nll * answer).sum(1) / answer.sum(1).clamp(min=1)


def induction_loss(model, ids: torch.Tensor, second: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean next-token loss over every token, mean loss on the second copies' tokens)``."""
    logits = model(input_ids=ids).logits[:, :-1].float()
    nll = torch.nn.functional.cross_entropy(logits.transpose(1, 2), ids[:, 1:], reduction="none")
    mask = second[:, 1:].float()
    return nll.mean(), (nll * mask).sum() / mask.sum()


# ---- checks -----------------------------------------------------------------------------------


@torch.no_grad()
def reading_check(model, processor, messages: list, targets: list, batch_size: int = 16) -> dict:
    """The held-out reading check: mean answer NLL (nats/token) over the examples, and its max."""
    model.eval()
    values = torch.cat(
        [
            answer_nll(model, processor, messages[lo : lo + batch_size], targets[lo : lo + batch_size])
            for lo in range(0, len(messages), batch_size)
        ]
    )
    model.train()
    return {"reading_nll": float(values.mean()), "reading_nll_max": float(values.max()), "n": len(values)}


@torch.no_grad()
def induction_check(model, ids: torch.Tensor, second: torch.Tensor) -> float:
    model.eval()
    loss = float(induction_loss(model, ids, second)[1])
    model.train()
    return loss


# ---- the stage --------------------------------------------------------------------------------


@dataclass
class _State:
    """Where the stage is, saved with each checkpoint (``state.json``)."""

    phase: str = "induction"
    step: int = 0  # steps done in this phase
    total: int = 0  # steps done in all phases
    tokens: int = 0
    seconds: float = 0.0  # in steps and checks, not in start-up
    last_check: dict | None = None
    commits: list = field(default_factory=list)  # the source commit of each start (a resume may span several)


def _checkpoints(out: Path) -> list[Path]:
    root = out / "checkpoints"
    dirs = [d for d in root.glob("step_*") if d.is_dir() and d.name[5:].isdigit()] if root.is_dir() else []
    return sorted(dirs, key=lambda d: int(d.name[5:]))


def _optimizer(model, lr: float):
    # constant learning rate, no warm-up, no weight decay: what makes the copy head form early
    return torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.9, 0.98), weight_decay=0.0)


def build_base(cfg: JobConfig, out: Path, corpus: Corpus) -> Path:
    """The random start (``RUN/pretrain/random``): the tiny model with the fixed two-task tokenizer."""
    from ..models.tiny_model import build_tiny_model_of

    base = out / "random"
    if not (base / "config.json").exists():
        with atomic_dir(base) as tmp:
            build_tiny_model_of(tmp, corpus.texts(), cfg.model)
    return base


class Pretraining:
    """One ``stage=pretrain`` run into ``out``: the model, its data and held-out checks, its state."""

    def __init__(self, cfg: JobConfig, out: Path):
        p = self.p = cfg.pretrain
        self.cfg, self.out = cfg, out
        self.corpus = Corpus.generate(p.corpus_scenes, p.seed)
        self.words = self.corpus.words()
        torch.manual_seed(p.seed)
        self.model, self.processor = load_model_and_processor(build_base(cfg, out, self.corpus), dtype=torch.float32)
        self.pool = min(p.induction_tokens, len(self.processor.tokenizer) - INDUCTION_FIRST_ID)
        self.held_induction = induction_batch(
            np.random.default_rng(p.seed + 1), p.induction_batch, p.induction_length, self.pool
        )
        self.held_reading = check_examples(Corpus.generate(max(1, p.check_samples // 8), p.seed + 1), p.check_samples)
        self.budget = {"induction": p.induction_steps, "reading": p.reading_steps}
        self.target = {"induction": p.induction_target, "reading": p.reading_target}
        self.lr = {"induction": p.induction_lr, "reading": p.reading_lr}
        self.state, self.optimizer = self._resume()
        from ..models.model_card import source_commit

        if source_commit() not in self.state.commits:
            self.state.commits.append(source_commit())

    def _resume(self):
        """The newest intact checkpoint's state, its weights loaded and its optimizer (a fresh
        start when there is none; a checkpoint that does not read is skipped, naming it)."""
        for ckpt in reversed(_checkpoints(self.out)):
            try:
                state = _State(**read_json(ckpt / "state.json"))
                weights = load_file(str(ckpt / "model.safetensors"))
                optim = torch.load(ckpt / "optimizer.pt", weights_only=True)
            except (OSError, ValueError, TypeError, RuntimeError, pickle.UnpicklingError) as err:
                print(f"pretrain: skipping checkpoint {ckpt}: {type(err).__name__}: {err}", flush=True)
                continue
            self.model.load_state_dict(weights)
            optimizer = _optimizer(self.model, self.lr[state.phase])
            optimizer.load_state_dict(optim)
            print(f"pretrain: resuming from {ckpt} ({state.phase}, step {state.step})", flush=True)
            return state, optimizer
        return _State(), _optimizer(self.model, self.lr["induction"])

    def _save(self) -> None:
        with atomic_dir(self.out / "checkpoints" / f"step_{self.state.total}") as tmp:
            save_file({k: v.contiguous() for k, v in self.model.state_dict().items()}, str(tmp / "model.safetensors"))
            torch.save(self.optimizer.state_dict(), tmp / "optimizer.pt")
            (tmp / "state.json").write_text(json.dumps(asdict(self.state)))
        for old in _checkpoints(self.out)[:-2]:
            shutil.rmtree(old, ignore_errors=True)

    def _step(self) -> dict:
        """One optimizer step of the current phase on the data of ``(seed, total step)``."""
        p, phase = self.p, self.state.phase
        rng = np.random.default_rng(derive_seed(p.seed, step=self.state.total))
        if phase == "induction":
            ids, second = induction_batch(rng, p.induction_batch, p.induction_length, self.pool)
            loss, copy_loss = induction_loss(self.model, ids, second)
            row, tokens = {"loss": loss.item(), "second_copy_loss": copy_loss.item()}, ids.numel()
        else:
            messages, targets = reading_examples(rng, self.corpus, self.words, p.reading_batch)
            loss = answer_nll(self.model, self.processor, messages, targets).mean()
            row = {"loss": loss.item()}
            tokens = sum(len(_target_ids(self.processor.tokenizer, t)) for t in targets)
        loss.backward()
        row["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip))
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.state.tokens += tokens
        return row

    def check(self) -> float:
        """The current phase's held-out check: second-copy loss, or the reading check's answer NLL."""
        if self.state.phase == "induction":
            return induction_check(self.model, *self.held_induction)
        return reading_check(self.model, self.processor, *self.held_reading)["reading_nll"]

    def _phase(self, log: MetricsLog) -> bool:
        """The current phase to its end: its check passed (True) or its step budget spent."""
        s, budget = self.state, self.budget[self.state.phase]
        console = "console" in self.cfg.trainer.logger
        with tqdm(
            total=budget, initial=s.step, desc=f"pretrain {s.phase}", dynamic_ncols=True, disable=not console
        ) as bar:
            while s.step < budget:
                start = time.perf_counter()
                row = self._step()
                s.step, s.total = s.step + 1, s.total + 1
                passed = False
                if s.step % self.p.check_every == 0 or s.step == budget:
                    value = self.check()
                    row[f"check_{s.phase}"] = value
                    s.last_check = {"phase": s.phase, "step": s.step, "value": value}
                    passed = value <= self.target[s.phase]
                    bar.set_postfix(check=f"{value:.3f}")
                s.seconds += time.perf_counter() - start
                log.write(
                    s.total - 1,
                    {**row, "phase": s.phase, "phase_step": s.step, "tokens": s.tokens, "time_s": s.seconds},
                )
                bar.update(1)
                if passed or s.step % self.p.save_every == 0 or s.step == budget:
                    self._save()
                if passed:
                    return True
        return False

    def run(self) -> dict:
        """Both phases from where the state is, the final reading check, then ``out/model``."""
        s = self.state
        log = MetricsLog.of_job(self.cfg, self.out, "pretrain", step_key="step")
        log.truncate_after(s.total - 1)  # lines are 0-based steps, as SFT's
        try:
            while True:
                passed = self._phase(log)
                if s.phase == "reading":
                    break
                print(f"pretrain: induction {'passed' if passed else 'budget spent'} after {s.step} steps", flush=True)
                s.phase, s.step = "reading", 0
                self.optimizer = _optimizer(self.model, self.lr["reading"])
        finally:
            log.close()
        final = reading_check(self.model, self.processor, *self.held_reading)
        if final["reading_nll"] > self.p.reading_target:
            raise ValueError(
                f"pretrain: the reading check did not pass in pretrain.reading_steps={self.p.reading_steps} "
                f"steps: held-out answer NLL {final['reading_nll']:.4f} > pretrain.reading_target="
                f"{self.p.reading_target:g}; a rerun with more steps resumes from {self.out / 'checkpoints'}"
            )
        return self._finish(final)

    def _finish(self, final: dict) -> dict:
        from ..checkpoints import checkpoint, weights
        from ..models.model_card import pretrain_card

        s = self.state
        summary = {
            "steps": s.total,
            "induction_steps": s.total - s.step,
            "reading_steps": s.step,
            "tokens": s.tokens,
            "seconds": round(s.seconds, 1),
            "reading_check": final,
            "reading_target": self.p.reading_target,
            "commits": s.commits,
        }
        card = pretrain_card(self.cfg, self.out / "model", summary)
        checkpoint.save_merged_hf(self.model, self.out / "model", processor=self.processor, card=card)
        summary["weights_sha256"] = weights.dir_weights_hash(self.out / "model")
        write_provenance(self.out / "model", self.cfg, summary)
        atomic_write_json(self.out / "done.json", summary)
        print(
            f"pretrain: {self.out / 'model'}: reading NLL {final['reading_nll']:.4f} after {s.total} steps, "
            f"{s.tokens:,} tokens, {s.seconds / 60:.1f} min",
            flush=True,
        )
        return summary


PROVENANCE_FILE = "pretrain.json"


def write_provenance(model_dir: Path, cfg: JobConfig, summary: dict) -> None:
    """``model_dir/pretrain.json``: the run's summary (steps, tokens, time, commits, the final reading
    check) with its ``pretrain`` and ``model`` settings, which a test of the model reads back."""
    atomic_write_json(
        Path(model_dir) / PROVENANCE_FILE,
        {**summary, "seed": cfg.pretrain.seed, "pretrain": asdict(cfg.pretrain), "model": asdict(cfg.model)},
    )


#: What a pretraining run's result depends on: a resume (or a rerun of a finished run) that changes one
#: is refused. Step budgets, targets and the check and save cadence may change (a longer run resumes).
EXPERIMENT_KEYS = (
    *(f"model.{k}" for k in ("tiny_hidden", "tiny_layers", "tiny_heads", "tiny_kv_heads", "tiny_vision_depth")),
    *(f"model.{k}" for k in ("tiny_vision_hidden", "tiny_vocab_size", "seed", "max_pixels", "min_pixels")),
    *(f"pretrain.{k}" for k in ("induction_batch", "induction_length", "induction_tokens", "induction_lr")),
    *(f"pretrain.{k}" for k in ("reading_batch", "reading_lr", "check_samples", "corpus_scenes", "seed")),
    "optim.grad_clip",
)


def _check_same_experiment(cfg: JobConfig, out: Path) -> None:
    path = out / "config.json"
    if not path.exists():
        return
    refused, recorded = resume_differences(json.loads(path.read_text()), cfg)
    # (the RL jobs record pretrain.* as settings they never read; this stage reads them)
    changed = {k: v for k, v in {**refused, **recorded}.items() if k in EXPERIMENT_KEYS}
    if changed:
        changes = ", ".join(f"{key} {old!r} -> {new!r}" for key, (old, new) in changed.items())
        raise ValueError(
            f"pretrain: these settings differ from the pretraining run in {out} ({path}): {changes}; rerun "
            "with its settings, or with trainer.resume=never to start it over"
        )


def run_pretrain(cfg: JobConfig, out: Path) -> dict:
    """``stage=pretrain`` into ``out``: skipped when finished, else resumed from its newest checkpoint
    (``trainer.resume=never``: started over), refused when its settings changed the experiment."""
    from ..checkpoints import weights

    if cfg.trainer.resume == "never":
        for old in ("checkpoints", "model", "done.json", "metrics.jsonl", "config.json"):
            target = out / old
            shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
    elif cfg.trainer.resume != "auto":
        raise ValueError("trainer.resume: stage=pretrain resumes from its own run dir (auto) or starts over (never)")
    _check_same_experiment(cfg, out)
    finished = weights.trusted_summary(out / "done.json", out / "model", "weights_sha256")
    if finished is not None:
        print(f"pretrain: already finished ({out / 'done.json'} matches {out / 'model'}); nothing to do", flush=True)
        return finished
    save_config(cfg, out)
    return Pretraining(cfg, out).run()
