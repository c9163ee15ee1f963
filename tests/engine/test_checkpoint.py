"""Checkpoints: save/resume round trips (plain and FSDP2), merged HF export (hashes: test_weights.py)."""

import json
import os
import random
import re
import sys

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from recipe.fire_vla.engine.checkpoints import checkpoint as ckpt
from recipe.fire_vla.engine.checkpoints import resume, weights

# --------------------------------------------------------------------------- plain-module round trips


def _make(seed):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=1e-2)
    # warm-up then decay, so that a wrong scheduler position changes the result
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min(1.0, (s + 1) / 3) * 0.9**s)
    return model, optimizer, scheduler


def _train_step(model, optimizer, scheduler):
    # Data comes from the global RNGs, so a resume must also restore them to match exactly.
    x = torch.randn(5, 4) * (1 + np.random.rand()) + random.random()
    loss = (model(x) ** 2).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    scheduler.step()


def _seed_all(seed):
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_round_trip_plain_module(tmp_path):
    model, opt, sched = _make(0)
    _seed_all(1)
    for _ in range(3):
        _train_step(model, opt, sched)
    path = ckpt.save_training_state(tmp_path, 3, model, opt, sched, extra={"update": 3, "sampler": 15})
    assert path == tmp_path / "step_000003" and resume.is_complete(path)
    saved_params, saved_lr = _params(model), sched.get_last_lr()
    saved_moments = {k: {n: t.clone() for n, t in s.items()} for k, s in opt.state_dict()["state"].items()}
    _train_step(model, opt, sched)
    reference = _params(model)

    model2, opt2, sched2 = _make(123)  # different init: everything must come from the checkpoint
    _seed_all(999)
    extra = ckpt.load_training_state(path, model2, opt2, sched2)
    assert extra == {"update": 3, "sampler": 15}
    _assert_same(_params(model2), saved_params)
    assert sched2.get_last_lr() == saved_lr and sched2.last_epoch == 3
    state2 = opt2.state_dict()["state"]
    for k, moments in saved_moments.items():
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(state2[k][name], moments[name]), (k, name)
    _train_step(model2, opt2, sched2)
    _assert_same(_params(model2), reference)


def test_killed_run_resumes_from_last_complete_checkpoint(tmp_path):
    model, opt, sched = _make(0)
    _seed_all(1)
    for step in range(1, 6):
        _train_step(model, opt, sched)
        if step % 2 == 0:
            ckpt.save_training_state(tmp_path, step, model, opt, sched, extra={"update": step}, keep=None)
    uninterrupted = _params(model)
    # The kill hit while step 6 was being written: staging dir and a final-named dir without meta.json.
    (tmp_path / "step_000006.tmp" / "dcp").mkdir(parents=True)
    (tmp_path / "step_000006" / "dcp").mkdir(parents=True)
    (tmp_path / "step_000004.old-123").mkdir()  # killed between the two renames of a replace
    assert resume.latest_checkpoint(tmp_path) == tmp_path / "step_000004"
    path = resume.resolve_resume(tmp_path, "auto")
    assert path == tmp_path / "step_000004"

    model2, opt2, sched2 = _make(7)
    extra = ckpt.load_training_state(path, model2, opt2, sched2)
    for _step in range(extra["update"] + 1, 6):
        _train_step(model2, opt2, sched2)
    _assert_same(_params(model2), uninterrupted)
    # The next save of step 6 replaces the incomplete leftovers.
    _train_step(model2, opt2, sched2)
    ckpt.save_training_state(tmp_path, 6, model2, opt2, sched2, extra={"update": 6}, keep=None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_000002", "step_000004", "step_000006"]
    assert resume.latest_checkpoint(tmp_path) == tmp_path / "step_000006"


def test_keep_prunes_oldest_and_abandoned_newer(tmp_path):
    model, opt, sched = _make(0)
    for step in (1, 2, 3):
        ckpt.save_training_state(tmp_path, step, model, opt, sched, keep=2)
    assert [s for s, _ in resume.list_checkpoints(tmp_path)] == [2, 3]
    # A fresh run (resume='never') writing step 1 abandons the old run's later checkpoints.
    ckpt.save_training_state(tmp_path, 1, model, opt, sched, keep=2)
    assert [s for s, _ in resume.list_checkpoints(tmp_path)] == [1]


def test_resolve_resume_and_bad_input(tmp_path):
    assert resume.resolve_resume(tmp_path / "missing", "auto") is None
    model, opt, sched = _make(0)
    ckpt.save_training_state(tmp_path, 2, model, opt, sched)
    assert resume.resolve_resume(tmp_path, "never") is None
    assert resume.resolve_resume(tmp_path, str(tmp_path / "step_000002")) == tmp_path / "step_000002"
    (tmp_path / "step_000009").mkdir()
    with pytest.raises(ValueError, match="not a complete checkpoint"):
        resume.resolve_resume(tmp_path, str(tmp_path / "step_000009"))
    with pytest.raises(ValueError, match="not a complete checkpoint"):
        ckpt.load_training_state(tmp_path / "step_000009", model, opt, sched)
    with pytest.raises(ValueError, match="extra is not JSON"):
        ckpt.save_training_state(tmp_path, 3, model, opt, sched, extra={"t": torch.zeros(1)})
    with pytest.raises(ValueError, match="step must be"):
        ckpt.save_training_state(tmp_path, -1, model, opt, sched)
    with pytest.raises(ValueError, match="disagree"):
        ckpt.save_training_state(tmp_path, 3, model, opt, sched, rank=1, world_size=2)
    assert [s for s, _ in resume.list_checkpoints(tmp_path)] == [2]


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


# Ways the newest checkpoint can be broken on disk, and what the warning must say about it.
DAMAGE = {
    "truncated shard": (lambda d: _truncate(d / "dcp" / "__0_0.distcp"), r"dcp/__0_0\.distcp is truncated"),
    "missing shard": (lambda d: (d / "dcp" / "__0_0.distcp").unlink(), r"dcp/__0_0\.distcp is missing"),
    "missing .metadata": (lambda d: (d / "dcp" / ".metadata").unlink(), r"dcp/\.metadata is missing"),
    "corrupt .metadata": (lambda d: _truncate(d / "dcp" / ".metadata"), r"dcp/\.metadata cannot be read"),
    "bad meta.json": (lambda d: (d / "meta.json").write_text('{"format": 1, "st'), r"meta\.json: invalid JSON"),
    "missing meta.json": (lambda d: (d / "meta.json").unlink(), r"meta\.json is missing"),
    "bad extra.json": (lambda d: (d / "extra.json").write_text("{"), r"extra\.json: invalid JSON"),
    "bad rng json": (
        lambda d: (d / "rng" / "rank_00000.json").write_text("[1, 2"),
        r"rng/rank_00000\.json: invalid JSON",
    ),
    "truncated scheduler.pt": (lambda d: _truncate(d / "scheduler.pt"), r"scheduler\.pt cannot be read"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_resume_skips_a_broken_newest_checkpoint_with_a_warning(tmp_path, caplog, damage):
    model, opt, sched = _make(0)
    _seed_all(1)
    _train_step(model, opt, sched)
    ckpt.save_training_state(tmp_path, 1, model, opt, sched, extra={"update": 1}, keep=None)
    at_step_1 = _params(model)
    _train_step(model, opt, sched)
    ckpt.save_training_state(tmp_path, 2, model, opt, sched, extra={"update": 2}, keep=None)
    newest = tmp_path / "step_000002"
    breaks, problem = DAMAGE[damage]
    breaks(newest)
    with caplog.at_level("WARNING", logger="recipe.fire_vla.engine.checkpoints.resume"):
        path = resume.resolve_resume(tmp_path, "auto")
    assert path == tmp_path / "step_000001"
    assert re.search(f"skipping checkpoint {re.escape(str(newest))}: .*{problem}", caplog.text), caplog.text
    model2, opt2, sched2 = _make(5)
    assert ckpt.load_training_state(path, model2, opt2, sched2) == {"update": 1}
    _assert_same(_params(model2), at_step_1)
    # named explicitly, or loaded directly, the broken one is one clear error naming what is wrong
    with pytest.raises(ValueError, match=f"not a complete checkpoint.*{problem}"):
        resume.resolve_resume(tmp_path, str(newest))
    with pytest.raises(ValueError, match=f"not a complete checkpoint.*{problem}"):
        ckpt.load_training_state(newest, model2, opt2, sched2)


def test_resume_with_every_checkpoint_broken_starts_over_with_warnings(tmp_path, caplog):
    model, opt, sched = _make(0)
    for step in (1, 2):
        ckpt.save_training_state(tmp_path, step, model, opt, sched, keep=None)
        (tmp_path / f"step_{step:06d}" / "dcp" / ".metadata").unlink()
    with caplog.at_level("WARNING", logger="recipe.fire_vla.engine.checkpoints.resume"):
        assert resume.resolve_resume(tmp_path, "auto") is None
    assert [
        r.getMessage().split(":")[0] for r in caplog.records if r.name == "recipe.fire_vla.engine.checkpoints.resume"
    ] == [
        f"skipping checkpoint {tmp_path / 'step_000002'}",
        f"skipping checkpoint {tmp_path / 'step_000001'}",
    ]


def _full_model():
    torch.manual_seed(0)  # 4 MB of weights + 8 MB of AdamW moments per checkpoint
    model = torch.nn.Linear(1000, 1000)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model(torch.randn(2, 1000)).sum().backward()
    optimizer.step()
    return model, optimizer


def test_a_full_disk_fails_the_save_naming_the_path_and_frees_the_staging_dir(tmp_path, monkeypatch):
    """Issue 22, case 3, with an injected ENOSPC: one error naming the checkpoint and "no space
    left", no staging dir left, the older checkpoint intact and still the one to resume from."""
    import errno

    model, opt, sched = _make(0)
    first = ckpt.save_training_state(tmp_path, 1, model, opt, sched, extra={"update": 1}, writer="job-a")

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ckpt, "atomic_write_bytes", full)
    with pytest.raises(
        ckpt.CheckpointWriteError, match=re.escape(f"checkpoint {tmp_path / 'step_000002'}: no space left on device")
    ) as info:
        ckpt.save_training_state(tmp_path, 2, model, opt, sched, extra={"update": 2}, writer="job-a")
    assert info.value.errno == errno.ENOSPC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_000001"]
    assert resume.latest_checkpoint(tmp_path) == first and resume.checkpoint_problem(first) is None


def test_a_full_small_filesystem_fails_the_save_with_one_clear_error(tmp_path):
    """Issue 22, case 3, on a real full filesystem (a 30 MB tmpfs, as in the issue, where mounting is permitted): the
    third save runs out of space inside torch's writer, which reports no errno."""
    import subprocess

    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=30m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("mounting a small tmpfs is not permitted here (the injected-ENOSPC test covers the path)")
    try:
        model, opt = _full_model()
        with pytest.raises(ckpt.CheckpointWriteError, match=r"checkpoint .*step_0000\d\d: no space left on device"):
            for step in range(1, 10):
                ckpt.save_training_state(disk, step, model, opt, None, keep=None, writer="w")
        assert not [p.name for p in disk.iterdir() if ".tmp" in p.name]  # the partial save is gone
        complete = resume.list_checkpoints(disk)
        assert complete and all(resume.checkpoint_problem(path) is None for _, path in complete)
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_read_json_names_the_file(tmp_path):
    (tmp_path / "done.json").write_text('{"updates": 3,')
    with pytest.raises(ValueError, match=r"done\.json: invalid JSON \(.*line 1"):
        ckpt.read_json(tmp_path / "done.json")


# --------------------------------------------------------------------------- merged HF export


def _tiny_qwen2(seed, tie):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    config = Qwen2Config(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=64,
        tie_word_embeddings=tie,
    )
    torch.manual_seed(seed)
    return Qwen2ForCausalLM(config)


def _tiny_tokenizer():
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"<unk>": 0, "<pad>": 1, "go": 2, "left": 3}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>")


def test_save_merged_hf_plain_model(tmp_path):
    from transformers import PreTrainedTokenizerFast, Qwen2ForCausalLM

    model = _tiny_qwen2(0, tie=False)
    model.generation_config.do_sample = True
    model.generation_config.temperature = 0.2
    out = ckpt.save_merged_hf(model, tmp_path / "hf", processor=_tiny_tokenizer())
    assert out == tmp_path / "hf"
    loaded = Qwen2ForCausalLM.from_pretrained(out)
    _assert_same(loaded.state_dict(), model.state_dict())
    assert loaded.generation_config.temperature == 0.2
    assert PreTrainedTokenizerFast.from_pretrained(out)("go left")["input_ids"] == [2, 3]
    assert weights.dir_weights_hash(out) == weights.tensors_hash(model.state_dict())
    with pytest.raises(ValueError, match="not a transformers PreTrainedModel"):
        ckpt.save_merged_hf(torch.nn.Linear(2, 2), tmp_path / "bad")


# --------------------------------------------------------------------------- FSDP2, two ranks


def _fsdp_mlp(seed):
    from torch.distributed.fsdp import fully_shard

    model, optimizer, _ = _make(seed)
    for layer in (model[0], model[2]):
        fully_shard(layer)
    fully_shard(model)
    # optimizer over the (now DTensor) sharded parameters
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=1e-2)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min(1.0, (s + 1) / 3) * 0.9**s)
    return model, optimizer, scheduler


def _full_state(model, optimizer):
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict

    return get_state_dict(model, optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def _dist_worker(rank, world_size, phase, tmp):
    """One rank of a phase; on success it leaves without interpreter teardown.

    At interpreter finalisation gloo's C++ threads can still be joinable and abort the
    process ("terminate called without an active exception": seen once in CI, rank 0 of the
    load phase; pytorch/pytorch#179291 describes the class). The results are on disk by then,
    so the success path exits directly; a failure still raises and spawn reports it.
    """
    _dist_phase(rank, world_size, phase, tmp)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _dist_phase(rank, world_size, phase, tmp):
    from pathlib import Path

    import torch.distributed as dist
    from torch.distributed.fsdp import fully_shard

    tmp = Path(tmp)
    # a file rendezvous: no TCP store server thread on rank 0, no port to race for
    rendezvous = tmp / f"rendezvous_{phase}"
    dist.init_process_group("gloo", init_method=f"file://{rendezvous}", rank=rank, world_size=world_size)
    try:
        if phase == "save":
            model, opt, sched = _fsdp_mlp(0)
            _seed_all(100 + rank)  # each rank draws its own data
            for _ in range(2):
                _train_step(model, opt, sched)
            ckpt.save_training_state(
                tmp / "run", 2, model, opt, sched, extra={"update": 2}, rank=rank, world_size=world_size
            )
            saved = _full_state(model, opt)
            _train_step(model, opt, sched)
            after = _full_state(model, opt)[0]
            hf_model = _tiny_qwen2(0, tie=True)
            for layer in hf_model.model.layers:
                fully_shard(layer)
            fully_shard(hf_model)
            ckpt.save_merged_hf(hf_model, tmp / "hf", rank=rank)
            hf_full = ckpt.full_model_state_dict(hf_model)
            if rank == 0:
                torch.save({"saved": saved, "after": after, "hf": hf_full}, tmp / "reference.pt")
        else:
            model, opt, sched = _fsdp_mlp(55)
            _seed_all(7)
            extra = ckpt.load_training_state(resume.latest_checkpoint(tmp / "run"), model, opt, sched)
            assert extra == {"update": 2}
            loaded = _full_state(model, opt)
            _train_step(model, opt, sched)
            after = _full_state(model, opt)[0]
            if rank == 0:
                torch.save({"loaded": loaded, "after": after}, tmp / "resumed.pt")
    finally:
        dist.barrier()  # tearing down gloo while the peer is still mid-collective aborts the process
        dist.destroy_process_group()


def _assert_nested_equal(a, b, where=""):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_nested_equal(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_nested_equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.mark.dist
def test_fsdp2_two_ranks_save_resume_and_merged_hf(tmp_path):
    from transformers import Qwen2ForCausalLM

    mp.spawn(_dist_worker, args=(2, "save", str(tmp_path)), nprocs=2, join=True)
    mp.spawn(_dist_worker, args=(2, "load", str(tmp_path)), nprocs=2, join=True)
    reference = torch.load(tmp_path / "reference.pt", weights_only=True)
    resumed = torch.load(tmp_path / "resumed.pt", weights_only=True)
    _assert_nested_equal(resumed["loaded"][0], reference["saved"][0], "model")
    _assert_nested_equal(resumed["loaded"][1], reference["saved"][1], "optim")
    _assert_nested_equal(resumed["after"], reference["after"], "after one more step")
    assert sorted(p.name for p in (tmp_path / "run" / "step_000002" / "rng").iterdir()) == [
        "rank_00000.json",
        "rank_00001.json",
    ]

    config = json.loads((tmp_path / "hf" / "config.json").read_text())
    assert config["architectures"] == ["Qwen2ForCausalLM"] and config["tie_word_embeddings"] is True
    loaded = Qwen2ForCausalLM.from_pretrained(tmp_path / "hf")
    _assert_same(loaded.state_dict(), reference["hf"])
    assert loaded.lm_head.weight.data_ptr() == loaded.model.embed_tokens.weight.data_ptr()  # still tied
    from safetensors import safe_open

    with safe_open(tmp_path / "hf" / "model.safetensors", "pt") as f:
        assert "lm_head.weight" not in f.keys()  # tied weight written once
    # so the directory's hash is that of the full state dict without the tied copy
    untied = {k: v for k, v in reference["hf"].items() if k != "lm_head.weight"}
    assert weights.dir_weights_hash(tmp_path / "hf") == weights.tensors_hash(untied)


class _Payload:
    """Unpickled with the full unpickler, this runs ``touch MARKER`` (what a crafted file would do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _craft_metadata(step_dir, marker):
    import pickle

    (step_dir / "dcp" / ".metadata").write_bytes(pickle.dumps(_Payload(marker)))


def test_a_crafted_dcp_metadata_runs_nothing_and_is_one_error_naming_it(tmp_path):
    root = tmp_path / "checkpoints"
    model, opt, sched = _make(0)
    _train_step(model, opt, sched)
    ckpt.save_training_state(root, 1, model, opt, sched, keep=None)
    ckpt.save_training_state(root, 2, model, opt, sched, keep=None)
    newest = root / "step_000002"
    marker = tmp_path / "ran"
    _craft_metadata(newest, marker)
    refused = rf"{re.escape(str(newest / 'dcp' / '.metadata'))}: names posix\.system.*refused without unpickling"
    # named (trainer.resume=DIR), found by auto-resume (not skipped as a cut save), or loaded directly
    with pytest.raises(ValueError, match=refused):
        resume.resolve_resume(root, str(newest))
    with pytest.raises(ValueError, match=refused):
        resume.resolve_resume(root, "auto")
    with pytest.raises(ValueError, match=refused):
        ckpt.load_training_state(newest, *_make(1))
    assert not marker.exists()
    # the same file is what torch's own reader would have run
    from torch.distributed.checkpoint import FileSystemReader

    try:
        FileSystemReader(newest / "dcp").read_metadata()
    except Exception:
        pass
    assert marker.exists()


def test_the_restricted_reader_loads_a_real_checkpoint_as_dcp_does(tmp_path):
    from torch.distributed.checkpoint import FileSystemReader

    from recipe.fire_vla.engine.checkpoints.dcp_metadata import SafeFileSystemReader

    model, opt, sched = _make(0)
    _train_step(model, opt, sched)
    path = ckpt.save_training_state(tmp_path, 1, model, opt, sched)
    ours, theirs = SafeFileSystemReader(path / "dcp").read_metadata(), FileSystemReader(path / "dcp").read_metadata()
    assert ours.state_dict_metadata == theirs.state_dict_metadata
    assert ours.storage_data == theirs.storage_data
