"""FIRE-VLA inside verl 0.9.1: entry-point registration and the registered functions, on verl's
own DataProto / TensorDict batches. Skipped (with the reason shown by ``-ra``) without verl."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("verl", reason="verl is not installed (pip install -e '.[verl]'; see docs/verl.md)")

from omegaconf import OmegaConf  # noqa: E402
from tensordict import NonTensorStack  # noqa: E402
from verl import DataProto  # noqa: E402
from verl.utils import tensordict_utils as tu  # noqa: E402

from fire_plugin.hooks import FireAdvantage, PSDLossTerm  # noqa: E402
from fire_plugin.integrations import verl as fv  # noqa: E402
from fire_plugin.psd import PSDBatch  # noqa: E402
from fire_plugin.reward import compute_score as core_compute_score  # noqa: E402
from fire_plugin.settings import FireSettings  # noqa: E402
from fire_plugin.trajectory import format_answer  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
GT = [[0.0, 0.0]] * 6
OFF_BY_ONE = format_answer([[1.0, 0.0]] * 6)  # every waypoint 1 m off: msd 1 -> r = 1/2, l2 = 1


def _actor_config():
    import verl as verl_pkg
    from verl.utils.config import omega_conf_to_dataclass

    cfg = OmegaConf.load(Path(verl_pkg.__file__).parent / "trainer/config/_generated_ppo_trainer.yaml")
    cfg.actor_rollout_ref.actor.ppo_micro_batch_size_per_gpu = 2
    return omega_conf_to_dataclass(cfg.actor_rollout_ref.actor)


# ---- registration ----------------------------------------------------------------------------


def test_import_verl_runs_our_entry_points():
    # A fresh interpreter that only imports verl: verl itself must load both plugins.
    probe = (
        "import json, sys, verl\n"
        "from verl.trainer.ppo import core_algos\n"
        "from verl.trainer.distillation.losses import DISTILLATION_LOSS_REGISTRY as D\n"
        "from verl.trainer.ppo.v1.trainer_base import TRAINER_REGISTRY as T\n"
        "print(json.dumps({'mods': [m for m in ('fire_plugin.integrations.verl', 'recipe.fire_vla.hosts.verl')"
        " if m in sys.modules], 'adv': 'fire_grpo' in core_algos.ADV_ESTIMATOR_REGISTRY,"
        " 'psd': 'fire_psd' in D, 'trainer': 'fire_sync' in T}))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr[-2000:]
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert found == {
        "mods": ["fire_plugin.integrations.verl", "recipe.fire_vla.hosts.verl"],
        "adv": True,
        "psd": True,
        "trainer": True,
    }, "is the package installed (pip install -e '.[verl]')?"


def _verl_scores(path, name, texts, gt, data_source):
    """Each text scored by verl's naive reward manager with the custom reward ``path``/``name``."""
    from verl.trainer.ppo.reward import load_reward_manager

    from recipe.fire_vla.engine.models.tiny_model import build_tokenizer

    tok = build_tokenizer(list(texts), vocab_size=300)
    cfg = OmegaConf.create(
        {
            "reward": {
                "custom_reward_function": {"path": path, "name": name},
                "reward_manager": {"source": "register", "name": "naive"},
            }
        }
    )
    manager = load_reward_manager(cfg, tok)
    results = []
    for text in texts:
        response = torch.tensor([tok.encode(text, add_special_tokens=False)])
        prompt = torch.tensor([[1, 2]])
        data = DataProto.from_dict(
            tensors={
                "prompts": prompt,
                "responses": response,
                "attention_mask": torch.ones(1, prompt.shape[1] + response.shape[1], dtype=torch.long),
            },
            non_tensors={
                "data_source": np.array([data_source], dtype=object),
                "reward_model": np.array([{"ground_truth": json.dumps(gt)}], dtype=object),
            },
        )
        results.append(manager.loop.run_until_complete(manager.run_single(data)))
    return results


def test_custom_reward_function_through_verls_reward_manager():
    results = _verl_scores(
        "pkg://fire_plugin.integrations.verl", "compute_score", (OFF_BY_ONE, "no answer here"), GT, "fire_vla"
    )
    assert results[0]["reward_score"] == pytest.approx(0.5)  # 1 / (1 + 1)
    assert results[0]["reward_extra_info"]["valid"] is True and results[0]["reward_extra_info"]["l2"] == 1.0
    assert results[1]["reward_score"] == 0.0 and results[1]["reward_extra_info"]["valid"] is False
    assert results[0]["reward_extra_info"] == core_compute_score("fire_vla", OFF_BY_ONE, GT)


def test_second_task_reward_through_verls_reward_manager():
    """The reaching task's reward plugs into verl by path and name, as the README says."""
    from recipe.fire_vla.tasks.reaching import reaching_score

    gt = [[0.3, 0.1, 0.2]] * 8
    miss = format_answer([[0.35, 0.1, 0.2]] * 8)  # 5 cm (one tolerance) off everywhere -> r = 1/2
    result, driving_answer = _verl_scores(
        "pkg://recipe.fire_vla.tasks.reaching", "reaching_score", (miss, OFF_BY_ONE), gt, "reaching"
    )
    assert result["reward_score"] == pytest.approx(0.5)
    assert result["reward_extra_info"]["l2"] == pytest.approx(0.05)
    assert result["reward_extra_info"] == reaching_score("reaching", miss, gt)
    assert driving_answer["reward_score"] == 0.0  # six 2-D pairs are not eight 3-D points


# ---- advantage + route (Eq. 2-4) ---------------------------------------------------------


def _reward_batch(scores, uids, response_len=3):
    """verl batch with the score on each response's last token (as verl's rm_scores)."""
    rewards = torch.zeros(len(scores), response_len)
    rewards[:, -1] = torch.tensor(scores)
    mask = torch.ones(len(scores), response_len)
    return DataProto.from_dict(
        tensors={"token_level_rewards": rewards, "response_mask": mask},
        non_tensors={"uid": np.array(uids, dtype=object)},
    )


def test_fire_grpo_through_verls_compute_advantage():
    from verl.trainer.ppo.ray_trainer import compute_advantage

    # groups (G = 2): a [0.1, 0.1], b [0.5, 0.3], c [0.9, 0.7], d [0, 0] (both invalid); interleaved.
    scores = [0.5, 0.1, 0.9, 0.0, 0.3, 0.1, 0.7, 0.0, 0.0]
    uids = ["b", "a", "c", "d", "b", "a", "c", "d", "pad"]
    data = _reward_batch(scores, uids)
    data.batch["response_mask"][-1] = 0  # verl's DP padding sample: no response tokens
    cfg = OmegaConf.create({"adv_estimator": "fire_grpo", "fire": {"quantile": 0.5}})
    out = compute_advantage(data, adv_estimator="fire_grpo", config=cfg)
    # Q_0.5 over the 4 groups: means [0, .1, .4, .8] -> .25; stds [0, 0, .1, .1] -> .05.
    # Routed: a (mean .1, std 0, valid 1). d has valid 0; b, c have std .1 > .05.
    routed = out.batch["returns"][:, 0]
    assert routed.tolist() == [0, 1, 0, 0, 0, 1, 0, 0, 0]
    # Eq. 2: b and c are +-0.1 / (0.1 + 1e-6) = +-0.99999000010; a, d, pad are 0.
    adv = out.batch["advantages"][:, 0]
    expected = [0.9999900001, 0, 0.9999900001, 0, -0.9999900001, 0, -0.9999900001, 0, 0]
    assert adv.tolist() == pytest.approx(expected, abs=1e-6)
    assert torch.equal(out.batch["advantages"][:, 1:], out.batch["advantages"][:, :1].expand(-1, 2))
    # the same numbers as the plugin core on the [N, G] layout
    core = FireAdvantage(FireSettings(route_quantile=0.5))(
        torch.tensor([[0.5, 0.3], [0.1, 0.1], [0.9, 0.7], [0.0, 0.0]]),
        torch.tensor([[1, 1], [1, 1], [1, 1], [0, 0]]).bool(),
    )
    assert adv[[0, 4, 1, 5, 2, 6, 3, 7]].tolist() == pytest.approx(core.advantages.flatten().tolist(), abs=1e-6)
    assert core.routed.tolist() == [False, True, False, False]


def test_fire_grpo_route_controls_through_verls_compute_advantage():
    """algorithm.fire.route (issue 30): every valid group, or as many random valid groups as Eq. 4 routes,
    drawn from a seed of the step's uids (the same uids: the same draw)."""
    from verl.trainer.ppo.ray_trainer import compute_advantage

    scores = [0.5, 0.1, 0.9, 0.0, 0.3, 0.1, 0.7, 0.0]  # groups b, a, c, d as above (d invalid)
    uids = ["b", "a", "c", "d", "b", "a", "c", "d"]

    def routed(route, batch_uids=uids):
        cfg = OmegaConf.create({"adv_estimator": "fire_grpo", "fire": {"route_quantile": 0.5, "route": route}})
        out = compute_advantage(_reward_batch(scores, batch_uids), adv_estimator="fire_grpo", config=cfg)
        return out.batch["returns"][:, 0].tolist()

    assert routed("unresolved") == [0, 1, 0, 0, 0, 1, 0, 0]
    assert routed("valid") == [1, 1, 1, 0, 1, 1, 1, 0]
    draws = {tuple(routed("random", [f"{u}{step}" for u in uids])) for step in range(8)}
    for draw in draws:  # one group (the gate's count), never the invalid d, both responses of the group
        assert sum(draw) == 2 and draw[3] == draw[7] == 0 and draw[:4] == draw[4:]
    assert len(draws) > 1 and routed("random") == routed("random")


def test_fire_grpo_refuses_what_it_cannot_route():
    from verl.trainer.ppo.ray_trainer import compute_advantage

    uneven = _reward_batch([0.5, 0.3, 0.1], ["b", "b", "a"])
    with pytest.raises(ValueError, match="same number of responses"):
        compute_advantage(uneven, adv_estimator="fire_grpo", config=OmegaConf.create({}))
    with pytest.raises(ValueError, match="use_kl_in_reward"):
        compute_advantage(
            _reward_batch([0.5, 0.3], ["b", "b"]),
            adv_estimator="fire_grpo",
            config=OmegaConf.create({"use_kl_in_reward": True}),
        )
    with pytest.raises(ValueError, match="unknown keys"):
        fv.FireSettings.from_config({"fire": {"quantle": 0.3}})


def test_fire_knobs_share_the_recipes_names_and_the_old_names_still_work():
    from dataclasses import asdict

    from fire_plugin.settings import PAPER
    from recipe.fire_vla.config import AlgorithmConfig

    shared = asdict(PAPER)
    assert {k: v for k, v in asdict(fv.FireSettings()).items() if k in shared} == shared
    recipe = asdict(AlgorithmConfig())
    assert {k: recipe[k] for k in shared} == shared  # one name, one default, both hosts
    with pytest.warns(FutureWarning, match=r"algorithm.fire.lam is deprecated.*use algorithm.fire.psd_lambda"):
        old = fv.FireSettings.from_config({"fire": {"quantile": 0.2, "lam": 0.3, "cap": 0.04}})
    assert (old.route_quantile, old.psd_lambda, old.jsd_cap) == (0.2, 0.3, 0.04)
    with pytest.raises(ValueError, match="both 'beta' .* and 'jsd_beta'"):
        fv.FireSettings.from_config({"fire": {"beta": 0.4, "jsd_beta": 0.4}})
    with pytest.raises(ValueError, match=r"algorithm.fire.route_quantile: expected a number in \[0.0, 1.0\]"):
        fv.FireSettings.from_config({"fire": {"route_quantile": 2.0}})


# ---- PSD term (Eq. 6-8) in the actor loss ------------------------------------------------


def _micro_batch(
    prompt_lens, answer_masks, routed, advantages, teacher, uids, normalizer, batch_tokens, dp_size=1, temperature=1.0
):
    """A micro-batch laid out as verl's v1 actor sees it: nested prompt/response fields."""
    resp_lens = [len(m) for m in answer_masks]
    nested = lambda rows: torch.nested.as_nested_tensor(rows, layout=torch.jagged)  # noqa: E731
    prompts = [torch.arange(p) % 4 for p in prompt_lens]  # token ids < V
    responses = [(torch.arange(r) + 1) % 4 for r in resp_lens]
    return tu.get_tensordict(
        {
            "prompts": nested(prompts),
            "responses": nested(responses),
            "input_ids": nested([torch.cat([p, r]) for p, r in zip(prompts, responses)]),
            "response_mask": nested([torch.ones(r, dtype=torch.long) for r in resp_lens]),
            "old_log_probs": nested([torch.full((r,), math.log(0.25)) for r in resp_lens]),
            "advantages": nested([torch.full((r,), float(a)) for r, a in zip(resp_lens, advantages)]),
            "returns": nested([torch.full((r,), float(z)) for r, z in zip(resp_lens, routed)]),
            fv.ANSWER_MASK_FIELD: nested([torch.tensor(m) for m in answer_masks]),
            "teacher_ids": nested([t[0] for t in teacher]),
            "teacher_logprobs": nested([t[1] for t in teacher]),
            "uid": NonTensorStack(*uids),
        },
        {
            "dp_size": dp_size,
            "batch_num_tokens": batch_tokens,
            "global_batch_size": None,
            fv.NORMALIZER_KEY: normalizer,
            "temperature": temperature,
        },
    )


def _run(loss_fn, logits, data):
    """verl's two calls: the logits processor, then the loss on the model output."""
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), data["input_ids"].offsets()[1:]])
    labels = torch.roll(data["input_ids"].values(), -1)
    logprobs = torch.log_softmax(logits, -1).gather(-1, labels[:, None])[:, 0]
    div = loss_fn(student_logits=logits[None], data=data)[fv.PSD_DIV_KEY][0]
    output = {
        "log_probs": torch.nested.nested_tensor_from_jagged(logprobs, offsets),
        fv.PSD_DIV_KEY: torch.nested.nested_tensor_from_jagged(div, offsets),
    }
    return loss_fn(model_output=output, data=data)[0]


def test_fire_loss_hand_computed():
    # V = 4, student logits 0 -> P_S top-1 = 1/4, residual 3/4. Sample 0 (routed, A = +1):
    # prompt 2, response 3, answer tokens 1-2 whose teacher top-1 has p = 1/2 and 9/10.
    # Sample 1 (not routed, A = -1): prompt 2, response 2.
    # JSD(beta=1/2): [1/4,3/4] vs [1/2,1/2] = 0.0338220756; vs [9/10,1/10] = 0.2381455 -> cap 0.05.
    # PSD = (0.0338220756 + 0.05) / D_B=2 = 0.0419110378. GRPO: ratio 1, token-mean
    # (-3 + 2) / 5 = -0.2. Eq. 8: -0.2 + 0.1 * 0.0419110378 = -0.1958088962.
    lp = torch.zeros(7, 1)
    lp[3, 0], lp[4, 0] = math.log(0.5), math.log(0.9)  # rows P - 1 + r predict response token r
    teacher = [
        (torch.full((5, 1), 2, dtype=torch.int32), lp[:5]),
        (torch.zeros(4, 1, dtype=torch.int32), torch.zeros(4, 1)),
    ]
    data = _micro_batch(
        [2, 2], [[0, 1, 1], [0, 0]], [1, 0], [1.0, -1.0], teacher, ["g0", "g1"], normalizer=2, batch_tokens=5
    )
    logits = torch.zeros(9, 4, requires_grad=True)
    loss = _run(fv.FireActorLoss(_actor_config()), logits, data)
    assert float(loss.detach()) == pytest.approx(-0.1958088962, abs=1e-7)
    # the plugin core on the same inputs: PSDLossTerm over the two routed answer rows
    core, _ = PSDLossTerm()(
        torch.tensor(-0.2),
        logits.detach()[[3, 4]],
        PSDBatch(
            torch.tensor([[0, 1, 1], [0, 0, 0]]).bool(),
            torch.tensor([True, False]),
            torch.tensor([0, 1]),
            2,
            torch.tensor([[2], [2]]),
            lp[[3, 4]],
        ),
    )
    assert float(loss.detach()) == pytest.approx(float(core), abs=1e-7)


def _random_case(seed=0):
    # 4 responses, groups g0 (routed) and g1; prompts of 3-4 tokens, responses of 4-5; k = 3, V = 6
    gen = torch.Generator().manual_seed(seed)
    prompt_lens, masks = [3, 4, 3, 4], [[0, 1, 1, 0], [0, 1, 1, 1, 0], [1, 1, 0, 0], [0, 0, 1, 1, 0]]
    routed, advantages, uids = [1, 1, 0, 0], [0.7, -0.7, 1.0, -1.0], ["g0", "g0", "g1", "g1"]
    teacher = []
    for p, m in zip(prompt_lens, masks):
        top = torch.topk(torch.log_softmax(torch.randn(p + len(m), 6, generator=gen), -1), 3)
        teacher.append((top.indices.to(torch.int32), top.values))
    logits = torch.randn(sum(prompt_lens) + sum(map(len, masks)), 6, generator=gen)
    normalizer = sum(sum(m) for m, z in zip(masks, routed) if z)  # D_B = 2 + 3 = 5
    return prompt_lens, masks, routed, advantages, teacher, uids, normalizer, logits


def _loss_and_grad(parts, dp_size):
    """Sum of micro-batch losses (divided by dp_size: the DP all-reduce averages) and the grad."""
    prompt_lens, masks, routed, advantages, teacher, uids, normalizer, logits = _random_case()
    leaf = logits.clone().requires_grad_(True)
    batch_tokens = sum(map(len, masks))
    sizes = [p + len(m) for p, m in zip(prompt_lens, masks)]
    starts = np.cumsum([0] + sizes)
    loss_fn, total = fv.FireActorLoss(_actor_config()), 0.0
    for rows in parts:
        data = _micro_batch(
            [prompt_lens[i] for i in rows],
            [masks[i] for i in rows],
            [routed[i] for i in rows],
            [advantages[i] for i in rows],
            [teacher[i] for i in rows],
            [uids[i] for i in rows],
            normalizer,
            batch_tokens,
            dp_size=dp_size,
        )
        packed = torch.cat([leaf[starts[i] : starts[i] + sizes[i]] for i in rows])  # this part's packed rows
        loss = _run(loss_fn, packed, data) / dp_size
        loss.backward()
        total += float(loss.detach())
    return total, leaf.grad


def test_fire_loss_is_the_same_over_micro_batches_and_dp_ranks():
    whole, grad = _loss_and_grad([[0, 1, 2, 3]], dp_size=1)
    micro, micro_grad = _loss_and_grad([[0, 1], [2, 3]], dp_size=1)  # two micro-batches, one rank
    ranks, ranks_grad = _loss_and_grad([[0, 2], [1, 3]], dp_size=2)  # one micro-batch on each of 2 ranks
    assert micro == pytest.approx(whole, abs=1e-6) and ranks == pytest.approx(whole, abs=1e-6)
    assert torch.allclose(micro_grad, grad, atol=1e-6) and torch.allclose(ranks_grad, grad, atol=1e-6)
    assert float(grad.abs().sum()) > 0


def test_fire_loss_undoes_verls_temperature_and_guards_its_inputs():
    prompt_lens, masks, routed, advantages, teacher, uids, normalizer, logits = _random_case()
    loss_fn = fv.FireActorLoss(_actor_config())
    args = (prompt_lens, masks, routed, advantages, teacher, uids, normalizer, 18)
    at_one = loss_fn(student_logits=logits[None], data=_micro_batch(*args))[fv.PSD_DIV_KEY]
    at_two = loss_fn(student_logits=logits[None] / 2, data=_micro_batch(*args, temperature=2.0))[fv.PSD_DIV_KEY]
    assert torch.allclose(at_one, at_two, atol=1e-6) and int((at_one > 0).sum()) == normalizer
    data = _micro_batch(*args)
    del data[fv.ANSWER_MASK_FIELD]
    with pytest.raises(ValueError, match=fv.ANSWER_MASK_FIELD):
        loss_fn(student_logits=logits[None], data=data)
    from verl.trainer.distillation.losses import get_distillation_loss_fn

    with pytest.raises(ValueError, match="FireActorLoss"):
        get_distillation_loss_fn("fire_psd")(None, None, {}, None)


# ---- privileged teacher sequence (Eq. 5) -------------------------------------------------


def test_teacher_prompt_splice_and_row_alignment():
    # student prompt [1 2 3 <9> 4 5] (9 = end of the user turn), privileged ids [7 8], response [10 11]
    teacher_prompt = fv.privileged_teacher_prompt([1, 2, 3, 9, 4, 5], [7, 8], turn_end_id=9)
    assert teacher_prompt == [1, 2, 3, 7, 8, 9, 4, 5]
    rows = torch.arange(10)[:, None]  # teacher row t predicts teacher token t + 1
    ids, _ = fv.align_teacher_to_student(rows, rows.float(), student_prompt_len=6, teacher_prompt_len=8)
    # student rows 5, 6, 7 (predicting response tokens 0, 1 and the dummy end) <- teacher rows 7, 8, 9
    assert ids[:, 0].tolist() == [0, 1, 2, 3, 4, 7, 8, 9]
    assert (
        fv.privileged_insert_text([{"role": "user", "content": "go"}], GT)
        == "\n<priv>" + ", ".join(["(0.00, 0.00)"] * 6) + "</priv>"
    )
    assert fv.privileged_insert_text([{"role": "user", "content": [{"type": "text", "text": "go"}]}], GT).startswith(
        "<priv>"
    )
    with pytest.raises(ValueError, match="turn-end"):
        fv.privileged_teacher_prompt([1, 2], [7], turn_end_id=9)
