"""Weight identity (engine/checkpoints/weights.py): hashes computed by hand, and done.json trusted only when
the weights on disk still hash to what it stores."""

import hashlib

import pytest
import torch
from safetensors.torch import save_file

from recipe.fire_vla.engine.checkpoints import weights
from recipe.fire_vla.files import atomic_write_json


def _cut_in_half(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_tensors_hash_hand_computed_and_layout_independent(tmp_path):
    a = torch.tensor([1, 2], dtype=torch.uint8)
    b = torch.tensor([[7]], dtype=torch.uint8)
    # sorted names a, b; each contributes "name|dtype|shape\n" then its raw bytes
    expected = hashlib.sha256(b"a|torch.uint8|(2,)\n\x01\x02b|torch.uint8|(1, 1)\n\x07").hexdigest()
    assert weights.tensors_hash({"b": b, "a": a}) == expected

    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir(), two.mkdir()
    save_file({"a": a, "b": b}, one / "model.safetensors")
    save_file({"b": b}, two / "model-00001-of-00002.safetensors")
    save_file({"a": a}, two / "model-00002-of-00002.safetensors", metadata={"format": "pt"})
    assert weights.dir_weights_hash(one) == weights.dir_weights_hash(two) == expected
    save_file({"a": a, "b": b + 1}, one / "model.safetensors")
    assert weights.dir_weights_hash(one) != expected
    assert (
        weights.file_sha256(one / "model.safetensors")
        == hashlib.sha256((one / "model.safetensors").read_bytes()).hexdigest()
    )
    with pytest.raises(ValueError, match="no \\*.safetensors"):
        weights.dir_weights_hash(tmp_path)


def test_done_json_is_trusted_only_when_the_weights_hash_matches(tmp_path, caplog):
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    save_file({"w": torch.arange(64, dtype=torch.float32)}, str(model_dir / "model.safetensors"))
    (model_dir / "config.json").write_text("{}")
    digest = weights.dir_weights_hash(model_dir)
    done = tmp_path / "done.json"
    assert weights.trusted_summary(done, model_dir, "final_weights_sha256") is None  # not finished
    assert caplog.text == ""
    atomic_write_json(done, {"updates": 3, "final_weights_sha256": digest})
    assert weights.trusted_summary(done, model_dir, "final_weights_sha256")["updates"] == 3
    untrusted = {
        "no hash": lambda: atomic_write_json(done, {"updates": 3}),
        "bad JSON": lambda: done.write_text('{"updates": 3, "final_w'),
        "truncated weights": lambda: _cut_in_half(model_dir / "model.safetensors"),
        "other weights": lambda: save_file({"w": torch.zeros(64)}, str(model_dir / "model.safetensors")),
        "no weights": lambda: (model_dir / "model.safetensors").unlink(),
        "no config": lambda: (model_dir / "config.json").rename(model_dir / "config.bak"),
    }
    for case, breaks in untrusted.items():
        atomic_write_json(done, {"updates": 3, "final_weights_sha256": digest})
        save_file({"w": torch.arange(64, dtype=torch.float32)}, str(model_dir / "model.safetensors"))
        (model_dir / "config.json").write_text("{}")
        breaks()
        caplog.clear()
        with caplog.at_level("WARNING", logger="recipe.fire_vla.engine.checkpoints.weights"):
            assert weights.trusted_summary(done, model_dir, "final_weights_sha256") is None, case
        assert f"not trusting {done}" in caplog.text, case
