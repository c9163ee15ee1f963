"""The model card (``README.md``) of every model directory the recipe writes: what made it, from
which start, on what data, the key settings, the job's metrics at its end, how to load it, and
the run's whole config. The Hub reads the YAML front matter; loaders ignore the file.

The SFT and RL cards are written inside the merged model's staging directory
(``checkpoint.save_merged_hf``), so a killed save leaves neither weights nor card half-written.
"""

from __future__ import annotations

import importlib.metadata
import json
from dataclasses import asdict
from pathlib import Path

from ...config import JobConfig

#: The per-step numbers a card shows at the job's first and last step (those the job logged).
SHOWN = ("reward_mean", "valid_fraction", "mean_l2", "routed_groups", "psd_loss", "loss", "grad_norm", "lr")


def _version() -> str:
    try:
        return importlib.metadata.version("fire-vla")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "source tree"


def _front_matter(tags: list[str]) -> str:
    return "\n".join(
        [
            "---",
            "library_name: transformers",
            "pipeline_tag: image-text-to-text",
            "tags:",
            *[f"  - {t}" for t in tags],
            "---",
            "",
        ]
    )


def _table(rows: list[tuple[str, str]]) -> list[str]:
    return ["| | |", "| --- | --- |", *[f"| {key} | {value} |" for key, value in rows], ""]


def _metrics(rows: list[dict], step_key: str) -> list[str]:
    """The first and the last logged step, side by side, for the :data:`SHOWN` keys they hold."""
    if not rows:
        return ["No step was logged (metrics.jsonl is empty).", ""]
    first, last = rows[0], rows[-1]
    keys = [k for k in SHOWN if k in last]
    cell = lambda v: "n/a" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    return [
        f"| {step_key} | " + " | ".join(keys) + " |",
        "| --- " * (len(keys) + 1) + "|",
        *[
            f"| {row[step_key]} | " + " | ".join(cell(row.get(k)) for k in keys) + " |"
            for row in ((first, last) if len(rows) > 1 else (last,))
        ],
        "",
    ]


def _load(path: Path) -> list[str]:
    path_hint = str(path)
    return [
        "## Load it",
        "",
        "A stock Qwen2.5-VL directory, read offline (nothing is downloaded):",
        "",
        "```python",
        "from transformers import AutoModelForImageTextToText, AutoProcessor",
        f'model = AutoModelForImageTextToText.from_pretrained("{path_hint}", local_files_only=True)',
        f'processor = AutoProcessor.from_pretrained("{path_hint}", local_files_only=True)   # needs torchvision',
        "# without torchvision: recipe.fire_vla.engine.models.model.load_model_and_processor(path)",
        "```",
        "",
        f"vLLM: `vllm serve {path_hint}`; verl: `actor_rollout_ref.model.path={path_hint}`; this recipe: "
        f"`init_checkpoint={path_hint}` or `stage=eval eval.model={path_hint}`.",
        "",
    ]


def _config(cfg: JobConfig) -> list[str]:
    return [
        "## The run's config",
        "",
        "Resolved, as the job ran (the same as the job's `config.json`):",
        "",
        "```json",
        json.dumps(asdict(cfg), indent=1),
        "```",
        "",
    ]


def _data(cfg: JobConfig) -> str:
    root = cfg.data.root or str(Path(cfg.run_dir) / "data")
    return f"task `{cfg.task.name}` (reward `{cfg.task.reward}`), `{cfg.data.name}` records at `{root}`"


def pretrain_card(cfg: JobConfig, path: Path, summary: dict) -> str:
    """The reading base's card: what pretrained it, for how long, and its reading check."""
    p, check = cfg.pretrain, summary["reading_check"]
    lines = [
        _front_matter(["fire-vla", "pretrained", "tiny", "driving", "reaching"]),
        "# Tiny Qwen2.5-VL that reads its context",
        "",
        f"Pretrained by the FIRE-VLA recipe (fire-vla {_version()}, commit {' then '.join(summary['commits'])}, `stage=pretrain`, "
        "`recipe.fire_vla.engine.training.pretrain`) from random weights: an induction phase (random-token "
        "segments repeated once) and a reading phase (the driving and reaching prompts, text only, with a "
        "`<priv>` block of waypoints that the answer copies across a reasoning sentence). A base for the "
        "recipe's CPU runs whose privileged teacher can read `<priv>`; it knows no driving.",
        "",
        *_table(
            [
                ("command", f"`python -m recipe.fire_vla stage=pretrain {' '.join(_pretrain_keys(cfg))}`".rstrip()),
                (
                    "steps",
                    f"{summary['induction_steps']} induction (batch {p.induction_batch} x {p.induction_length} "
                    f"tokens, lr {p.induction_lr:g}) + {summary['reading_steps']} reading (batch {p.reading_batch}, "
                    f"lr {p.reading_lr:g})",
                ),
                ("tokens", f"{summary['tokens']:,}"),
                ("wall time", f"{summary['seconds'] / 60:.1f} min of steps on {_cpus()}"),
                (
                    "reading check",
                    f"{check['n']} held-out prompts of both tasks: answer NLL "
                    f"{check['reading_nll']:.4f} nats/token (max {check['reading_nll_max']:.4f}; target "
                    f"<= {summary['reading_target']:g})",
                ),
                (
                    "tokenizer",
                    f"byte-level BPE, {cfg.model.tiny_vocab_size} target, trained on "
                    f"{p.corpus_scenes} scenes of each task (seed {p.seed})",
                ),
            ]
        ),
        *_load(path),
        *_config(cfg),
    ]
    return "\n".join(lines)


def _pretrain_keys(cfg: JobConfig) -> list[str]:
    """The keys of ``model`` and ``pretrain`` that differ from the schema's defaults."""
    from ...config import ModelConfig, PretrainConfig

    out = []
    for name, now, default in (("model", cfg.model, ModelConfig()), ("pretrain", cfg.pretrain, PretrainConfig())):
        base = asdict(default)
        out += [f"{name}.{k}={v}" for k, v in asdict(now).items() if base[k] != v]
    return out


def source_commit() -> str:
    """The source tree's commit, marked when the tree differs from it."""
    import subprocess

    def git(*args: str) -> str:
        where = Path(__file__).parent
        return subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        return commit + (" with uncommitted changes" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


def _cpus() -> str:
    import os

    return f"{os.cpu_count()} CPUs" if not __import__("torch").cuda.is_available() else "a GPU"


def sft_card(cfg: JobConfig, path: Path, start: str, samples: int, steps: int, rows: list[dict], held_out: dict) -> str:
    """The SFT model's card: the common initial checkpoint of GRPO and FIRE-VLA."""
    s = cfg.sft
    lines = [
        _front_matter(["fire-vla", "sft", "vision-language-action", cfg.task.name]),
        "# FIRE-VLA common SFT checkpoint",
        "",
        f"Supervised fine-tuning by the FIRE-VLA recipe (fire-vla {_version()}, `stage=sft`): the start "
        "checkpoint of the GRPO baseline and of FIRE-VLA round 1 (paper Sec. 4.1).",
        "",
        *_table(
            [
                ("start", f"`{start}`"),
                ("data", f"{_data(cfg)}, {samples} samples of split `sft_train`"),
                ("steps", f"{steps} x batch {s.batch_size}"),
                (
                    "settings",
                    f"lr {s.lr:g} (cosine after warm-up), weight decay {cfg.optim.weight_decay:g}, "
                    f"grad clip {cfg.optim.grad_clip:g}, seed {cfg.trainer.seed}",
                ),
                (
                    "held-out check",
                    f"{held_out['n']} calibration prompts at T={cfg.rollout.eval_group_temperature:g}: "
                    f"valid {held_out['valid_fraction']:.3f}, reward {held_out['reward_mean']:.4f}",
                ),
            ]
        ),
        "## Metrics",
        "",
        *_metrics(rows, "step"),
        *_load(path),
        *_config(cfg),
    ]
    return "\n".join(lines)


def rl_card(
    cfg: JobConfig,
    path: Path,
    job: str,
    start: str,
    teacher: str | None,
    prompts: int,
    updates: int,
    rows: list[dict],
    totals: dict,
) -> str:
    """A GRPO or FIRE-VLA round model's card (``job``: ``grpo`` or ``fire/round<k>``)."""
    a, fire = cfg.algorithm, job.startswith("fire/")
    what = (
        f"FIRE-VLA round {cfg.round or 1} of {cfg.rounds}: GRPO plus privileged self-distillation (PSD) on "
        f"the routed groups (route `{a.route}`, quantile {a.route_quantile:g}, min valid {a.route_min_valid:g}; "
        f"PSD lambda {a.psd_lambda:g}, top-{a.top_k}, JSD beta {a.jsd_beta:g}, cap {a.jsd_cap:g}) from a frozen "
        f"teacher reading the `{a.teacher_context}` context"
        if fire
        else "standard GRPO, one continuous run"
    )
    rows_ = [("algorithm", what), ("start", f"`{start}`")]
    if teacher:
        rows_.append(("teacher", f"`{teacher}` (frozen)"))
    rollouts = updates * cfg.trainer.prompts_per_update * a.group_size
    rows_ += [
        ("data", f"{_data(cfg)}, {prompts} prompts"),
        (
            "updates",
            f"{updates} x {cfg.trainer.prompts_per_update} prompts x G={a.group_size} = {rollouts} "
            f"rollouts; {totals.get('routed_groups', 0)} groups routed to PSD in all",
        ),
        (
            "settings",
            f"lr {cfg.optim.lr:g} ({cfg.optim.schedule} after {cfg.optim.warmup_ratio:g} warm-up), "
            f"clip {a.clip_ratio:g}, KL {a.kl_coef:g}, rollout T={cfg.rollout.temperature:g} top-p "
            f"{cfg.rollout.top_p:g}, {cfg.rollout.max_response_tokens} response tokens, "
            f"{cfg.trainer.world_size} rank(s), seed {cfg.trainer.seed}",
        ),
    ]
    title = f"FIRE-VLA round {cfg.round or 1}" if fire else "GRPO baseline"
    lines = [
        _front_matter(["fire-vla", *(["psd"] if fire else []), "grpo", "vision-language-action", cfg.task.name]),
        f"# {title} (`{job}`)",
        "",
        f"Trained by the FIRE-VLA recipe (fire-vla {_version()}, job `{job}`).",
        "",
        *_table(rows_),
        "## Metrics",
        "",
        *_metrics(rows, "update"),
        *_load(path),
        *_config(cfg),
    ]
    return "\n".join(lines)


def base_card(path: Path, seed: int, sizes: dict) -> str:
    """The tiny random model's card: built offline, never trained."""
    return "\n".join(
        [
            _front_matter(["fire-vla", "random-init", "tiny"]),
            "# Tiny random Qwen2.5-VL",
            "",
            f"Built offline by the FIRE-VLA recipe (fire-vla {_version()}, "
            "`recipe.fire_vla.engine.models.tiny_model`): random weights (seed "
            f"{seed}) and a byte-level BPE tokenizer trained on the task's prompt and target texts. "
            "Not trained: the start of the recipe's CPU runs (`model=tiny`), for testing the machinery.",
            "",
            *_table([(k, str(v)) for k, v in sizes.items()]),
            *_load(path),
        ]
    )
