"""The verl host's teacher prompt ids equal the recipe's for the same sample, on the real Qwen2.5-VL
vocabulary (tests/qwen_vocab.py), whose merges join the prompt's final "." with "<priv>"'s "<"."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")


@pytest.mark.parametrize("text", ["Speed 4.20 m/s. Plan six waypoints.", "Plan six waypoints:", "Drive"])
def test_teacher_prompt_ids_equal_the_recipes(qwen_vocab_dir, text):
    import fire_plugin.integrations.verl as fv
    from fire_plugin.privileged import student_messages, teacher_messages
    from recipe.fire_vla.engine.models.model import chat_inputs, load_processor
    from recipe.fire_vla.hosts.verl import teacher_prompt_ids

    processor = load_processor(qwen_vocab_dir)
    future = np.array([[1.0 * t, 0.1 * t * t] for t in range(1, 7)])
    image = Image.fromarray(np.random.default_rng(0).integers(0, 256, (56, 56, 3), dtype=np.uint8))
    student = student_messages(text, image=image)

    def ids(messages):
        batch = chat_inputs(processor, [messages])
        return batch["input_ids"][0][batch["attention_mask"][0].bool()].tolist()

    def teacher_ids(messages):
        batch = chat_inputs(processor, [messages], privileged=True)
        return batch["input_ids"][0][batch["attention_mask"][0].bool()].tolist()

    sample = {"raw_prompt": student, "reward_model": {"ground_truth": future.tolist()}}
    assert teacher_prompt_ids(processor.tokenizer, ids(student), sample, fv.FireSettings()) == teacher_ids(
        teacher_messages(student, future)
    )
