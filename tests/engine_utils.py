"""Shared fixtures for engine tests: a tiny model on a tiny fake driving task, and configs."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from fire_plugin.privileged import student_messages, teacher_messages
from fire_plugin.trajectory import format_answer

CONF = str(Path(__file__).resolve().parents[1] / "conf")


@dataclass
class FakeSample:
    sample_id: str
    scene_id: str
    future: np.ndarray
    image: object
    meta: dict = field(default_factory=dict)


def fake_samples(n: int, seed: int = 0) -> list[FakeSample]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        speed = rng.uniform(2, 8)
        fut = np.stack([speed * 0.5 * np.arange(1, 7), rng.uniform(-0.5, 0.5) * np.arange(1, 7) ** 2 / 6], 1)
        img = Image.new("RGB", (56, 56), (int(20 * speed), 90, 60))
        out.append(FakeSample(f"s{i}", f"scene{i // 4}", fut.round(2), img))
    return out


def prompt_text(s: FakeSample) -> str:
    return f"speed {s.future[0, 0] * 2:.2f} m/s. Plan six waypoints."


def build_messages(s):
    return student_messages(prompt_text(s), image=s.image)


def build_teacher_messages(messages, s):
    return teacher_messages(messages, s.future)


def target(s) -> str:
    return f"keep lane. {format_answer(s.future)}"


def fake_task():
    """The driving task with these fake samples' prompts and targets."""
    import dataclasses

    from recipe.fire_vla.tasks import make_task

    return dataclasses.replace(
        make_task(),
        student_context=build_messages,
        sft_target=target,
        text_corpus=corpus,
        teacher_context=lambda s, messages: build_teacher_messages(messages, s),
    )


def corpus(samples):
    return [prompt_text(s) + " " + target(s) for s in samples] * 3


def config(overrides=()):
    """The typed job config (``JobConfig``) for ``overrides``, as ``python -m recipe.fire_vla`` builds it."""
    from recipe.fire_vla.config import as_config, compose_config

    return as_config(compose_config(overrides))


def run_view(run_dir, *overrides):
    """The read stages' view of ``run_dir`` (``RunView``): its saved config with ``overrides`` on
    top, as ``python -m recipe.fire_vla stage=eval|calibrate|report`` builds it."""
    from recipe.fire_vla.evaluation.view import RunView
    from recipe.fire_vla.saved_config import stage_config

    return RunView.of(stage_config([f"run_dir={run_dir}", *overrides])[0])


def build_tiny(out_dir, samples) -> str:
    from recipe.fire_vla.engine.models.tiny_model import build_tiny_model

    return str(
        build_tiny_model(out_dir, corpus(samples), seed=0, vocab_size=512, max_pixels=56 * 56, min_pixels=28 * 28)
    )


def small_cfg(run_dir, extra=()):
    return config(
        [
            f"run_dir={run_dir}",
            "trainer.prompts_per_update=2",
            "algorithm.group_size=2",
            "trainer.micro_batch_size=2",
            "rollout.max_response_tokens=12",
            "optim.lr=1e-3",
            "model.max_pixels=3136",
            "model.min_pixels=784",
            *extra,
        ]
    )


def load_tiny_vl(out_dir, n_samples: int = 8):
    """``(model, processor)``: the tiny Qwen2.5-VL built for ``n_samples`` fake samples in ``out_dir``,
    loaded for 28x28-56x56 images (what the forward-equivalence tests feed it)."""
    from recipe.fire_vla.engine.models import model as M

    path = build_tiny(Path(out_dir) / "m", fake_samples(n_samples))
    return M.load_model_and_processor(path, max_pixels=56 * 56, min_pixels=28 * 28)


def grads_of(model) -> dict:
    """Each parameter's gradient (cloned), then the gradients zeroed for the next backward."""
    grads = {n: p.grad.clone() for n, p in model.named_parameters()}
    model.zero_grad()
    return grads


def assert_same_grads(got: dict, expected: dict, rel: float = 1e-5) -> None:
    """Float rounding only: every gradient within ``rel`` of its own largest entry."""
    for name in expected:
        assert (got[name] - expected[name]).abs().max() <= rel * expected[name].abs().max(), name
