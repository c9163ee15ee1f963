"""The verl host's agent-loop worker (``recipe.fire_vla.hosts.verl``): the privileged teacher call
and the answer masks for the actor update, on verl's own classes. Skipped without verl."""

import asyncio

import pytest
import torch

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")

from omegaconf import OmegaConf  # noqa: E402

from fire_plugin.integrations import verl as fv  # noqa: E402
from fire_plugin.psd import routed_answer_tokens  # noqa: E402

GT = [[0.0, 0.0]] * 6


def test_fire_agent_loop_worker_scores_the_privileged_context():
    pytest.importorskip("transfer_queue", reason="verl's v1 agent loop needs TransferQueue")
    from fire_plugin.privileged import PrivilegedLeakError
    from recipe.fire_vla.engine.models.tiny_model import build_tokenizer
    from recipe.fire_vla.hosts.verl import FireAgentLoopWorker

    tok = build_tokenizer(["Drive. <priv>(0.00, 0.00)</priv> <answer>(1.00, 0.00)</answer>"], vocab_size=300)
    prompt = tok.encode("<|im_start|>user\nDrive.<|im_end|>\n<|im_start|>assistant\n", add_special_tokens=False)
    response = tok.encode("<answer>(1.00, 0.00)</answer>", add_special_tokens=False)
    seen = {}

    class Teacher:  # stands in for verl's teacher server: row t of the sequence holds value t
        async def compute_teacher_logprobs_single(self, sequence_ids, **kwargs):
            seen["ids"] = sequence_ids
            rows = torch.arange(len(sequence_ids))[:, None].repeat(1, 2)
            return rows.to(torch.int32), rows.float()

    class Output:
        multi_modal_data, mm_processor_kwargs, extra_fields = None, None, {}

    worker = object.__new__(FireAgentLoopWorker)
    worker.tokenizer, worker.distillation_enabled, worker.teacher_key = tok, True, "data_source"
    worker.teacher_server_manager = Teacher()
    worker.config = OmegaConf.create({"algorithm": {"fire": {}}})
    sample = {
        "raw_prompt": [{"role": "user", "content": "Drive."}],
        "reward_model": {"ground_truth": GT},
        "data_source": "fire_vla",
    }
    out = Output()
    asyncio.run(worker._compute_teacher_logprobs(out, prompt, response, validate=False, sample_kwargs=sample))
    priv = tok.encode("\n<priv>" + ", ".join(["(0.00, 0.00)"] * 6) + "</priv>", add_special_tokens=False)
    end = len(prompt) - 1 - prompt[::-1].index(tok.convert_tokens_to_ids("<|im_end|>"))
    assert seen["ids"] == prompt[:end] + priv + prompt[end:] + response
    shift = len(priv)
    rows = out.extra_fields["teacher_ids"][:, 0]
    assert len(rows) == len(prompt) + len(response)
    assert rows[len(prompt) - 1 :].tolist() == [t + shift for t in range(len(prompt) - 1, len(prompt) + len(response))]
    # the leak guard on the student side (the worker's error path: tests/hosts/test_verl_flow.py)
    from recipe.fire_vla.hosts.verl import teacher_prompt_ids

    sample["raw_prompt"] = [{"role": "user", "content": "Drive. <priv>(1, 2)</priv>"}]
    with pytest.raises(PrivilegedLeakError):
        teacher_prompt_ids(tok, prompt, sample, fv.FireSettings())
    # clean messages, but prompt ids that hold the sample's future as the hint writes it
    sample["raw_prompt"] = [{"role": "user", "content": "Drive."}]
    leaky = tok.encode(
        "<|im_start|>user\nDrive " + ", ".join(["(0.00, 0.00)"] * 6) + "<|im_end|>\n", add_special_tokens=False
    )
    with pytest.raises(PrivilegedLeakError, match="privileged future"):
        teacher_prompt_ids(tok, leaky, sample, fv.FireSettings())


def test_answer_masks_and_normaliser_for_the_actor_update():
    pytest.importorskip("transfer_queue", reason="verl's v1 trainer needs TransferQueue")
    from recipe.fire_vla.engine.models.tiny_model import build_tokenizer
    from recipe.fire_vla.hosts.verl import answer_masks

    tok = build_tokenizer(["ok <answer>(1.00, 2.00)</answer>"], vocab_size=300)
    ids = tok.encode("ok <answer>(1.00, 2.00)</answer>", add_special_tokens=False)
    truncated = tok.encode("ok <answer>(1.00", add_special_tokens=False)
    masks = answer_masks(tok, [ids, truncated, tok.encode("ok", add_special_tokens=False)])
    # tokens: 'ok' ' ' '<answer>' '(' '1' '.' '0' '0' ',' ' ' '2' '.' '0' '0' ')' '</answer>':
    # the 12 between the tags overlap the content span; the truncated answer keeps its 5 (App. B)
    assert masks[0].int().tolist() == [0, 0, 0] + [1] * 12 + [0]
    assert masks[1].int().tolist() == [0, 0, 0, 1, 1, 1, 1, 1] and not masks[2].any()
    assert routed_answer_tokens(masks, [True, False, True]) == int(masks[0].sum())
