"""Tiny offline Qwen2.5-VL factory: save/load round trip, chat inputs, forward, generate,
response offsets -> answer-token mask, privileged-marker ids, and a real-Qwen-layout directory."""

import json
import random
import re
import shutil

import pytest
import torch
from PIL import Image

from fire_plugin.privileged import PrivilegedLeakError, assert_no_leak, student_messages, teacher_messages
from fire_plugin.trajectory import answer_span, answer_token_mask
from recipe.fire_vla.engine.models import model as M
from recipe.fire_vla.engine.models import tiny_model as T

FUTURE = [[1.0, 0.0], [2.0, 0.1], [3.0, 0.2], [4.0, 0.3], [5.0, 0.4], [6.0, 0.5]]


def _corpus(n=300, seed=0):
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        pts = ", ".join(f"({rng.uniform(0, 30):.2f}, {rng.uniform(-3, 3):.2f})" for _ in range(6))
        out.append(
            f"Ego history: t=-{rng.randint(1, 3)}.0 s, x={rng.uniform(-20, 0):.2f}, y={rng.uniform(-1, 1):.2f}, "
            f"v={rng.uniform(0, 15):.2f} m/s. Predict the next 6 waypoints (x, y) every 0.5 s. "
            f"The road curves {rng.choice(['left', 'right'])}; keep the lane. <answer>{pts}</answer>"
        )
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path, model, processor = T.build_tiny_model(
        tmp_path_factory.mktemp("tiny") / "m", _corpus(), seed=0, return_objects=True
    )
    return path, model, processor


@pytest.fixture(scope="module")
def loaded(tiny):
    model, processor = M.load_model_and_processor(tiny[0])
    model.eval()
    return model, processor


def _image(value, size=112):
    return Image.new("RGB", (size, size), (value, 100, 200))


def test_save_load_is_bit_identical(tiny, loaded):
    _, built, built_proc = tiny
    model, processor = loaded
    assert type(model).__name__ == "Qwen2_5_VLForConditionalGeneration"
    assert type(processor) is M.ImageOnlyQwen2_5_VLProcessor
    assert not hasattr(processor, "video_processor")
    want, got = built.state_dict(), model.state_dict()
    assert want.keys() == got.keys() and len(want) > 0
    for name, tensor in want.items():
        assert got[name].dtype == tensor.dtype and torch.equal(got[name], tensor), name
    sample = "Ego history: v=3.25 m/s. <answer>(1.23, -0.45), (2.00, 0.10)</answer> <priv>(1.00, 2.00)</priv>"
    assert processor.tokenizer.encode(sample) == built_proc.tokenizer.encode(sample)
    assert processor.tokenizer.decode(processor.tokenizer.encode(sample)) == sample
    assert processor.chat_template == M.CHAT_TEMPLATE
    # Processor round trip: same pixels and ids for the same chat.
    msgs = [student_messages("Predict.", image=_image(30))]
    a, b = M.chat_inputs(built_proc, msgs), M.chat_inputs(processor, msgs)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_seed_fixes_the_weights(tmp_path, tiny):
    _, built, _ = tiny
    _, same, _ = T.build_tiny_model(tmp_path / "a", _corpus(), seed=0, return_objects=True)
    _, other, _ = T.build_tiny_model(tmp_path / "b", _corpus(), seed=1, return_objects=True)
    name = "model.language_model.layers.0.self_attn.q_proj.weight"
    assert torch.equal(same.state_dict()[name], built.state_dict()[name])
    assert not torch.equal(other.state_dict()[name], built.state_dict()[name])


def test_config_shapes(tiny):
    _, model, processor = tiny
    cfg, tok = model.config, processor.tokenizer
    # head_dim = 128 / 4 = 32 -> rotary half 16 = 4 + 6 + 6 (temporal, height, width).
    assert cfg.text_config.rope_parameters["mrope_section"] == [4, 6, 6]
    assert cfg.vision_config.out_hidden_size == cfg.text_config.hidden_size == 128
    assert cfg.text_config.vocab_size == len(tok) <= 1536 + len(T.TAG_TOKENS)
    assert cfg.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    assert cfg.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")


def test_tag_and_number_tokens(loaded):
    tok = loaded[1].tokenizer
    pieces = [tok.decode([i]) for i in tok.encode("<answer>(1.23, -0.45)</answer>", add_special_tokens=False)]
    # Tags are single tokens; Qwen's pre-tokenizer splits digits one by one.
    assert pieces[0] == "<answer>" and pieces[-1] == "</answer>"
    assert [p for p in pieces if p.isdigit()] == ["1", "2", "3", "0", "4", "5"]
    for special in M.QWEN_SPECIAL_TOKENS:
        assert len(tok.encode(special, add_special_tokens=False)) == 1, special


def test_chat_template_and_image_tokens(loaded):
    processor = loaded[1]
    batch = M.chat_inputs(processor, [student_messages("Predict.", image=_image(10))], return_texts=True)
    assert batch["texts"] == [
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>Predict.<|im_end|>\n"
        "<|im_start|>assistant\n"
    ]
    # 112x112 px / 14 px patches = 8x8 = 64 patches of 3*2*14*14 = 1176 values; 2x2 merge -> 16 tokens.
    assert batch["image_grid_thw"].tolist() == [[1, 8, 8]]
    assert tuple(batch["pixel_values"].shape) == (64, 1176)
    pad_id = processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert int((batch["input_ids"] == pad_id).sum()) == 16
    assert int(batch["mm_token_type_ids"].sum()) == 16
    no_prompt = processor.apply_chat_template(
        [{"role": "user", "content": "hi"}], tokenize=False, add_generation_prompt=False
    )
    assert no_prompt.endswith("<|im_start|>user\nhi<|im_end|>\n")


def test_forward_left_padded_batch_matches_single(loaded):
    model, processor = loaded
    short = student_messages("Go.", image=_image(20))
    long = student_messages("Ego history: x=-3.50, y=0.10, v=7.25 m/s. Predict 6 waypoints.", image=_image(90))
    batch = M.chat_inputs(processor, [short, long])
    mask = batch["attention_mask"]
    assert mask[0, 0] == 0 and mask[1].all() and mask[:, -1].all()  # left padding
    with torch.no_grad():
        logits = model(**batch).logits
        alone = model(**M.chat_inputs(processor, [short])).logits
    assert logits.shape == (2, mask.shape[1], model.config.text_config.vocab_size)
    assert torch.isfinite(logits).all()
    # The padded row's last-token logits equal those of the prompt run alone (mRoPE respects the mask).
    assert torch.allclose(logits[0, -1], alone[0, -1], atol=1e-4)


def test_generate_sampling(loaded):
    model, processor = loaded
    batch = M.chat_inputs(processor, [student_messages(f"Predict {i}.", image=_image(40 * i)) for i in range(4)])
    torch.manual_seed(0)
    with torch.no_grad():
        out = model.generate(**batch, do_sample=True, temperature=1.0, max_new_tokens=8, min_new_tokens=8)
    prompt_len = batch["input_ids"].shape[1]
    assert out.shape == (4, prompt_len + 8)
    assert torch.equal(out[:, :prompt_len], batch["input_ids"])
    assert int(out.max()) < len(processor.tokenizer)


def test_response_offsets_give_the_answer_mask(loaded):
    tok = loaded[1].tokenizer
    response = "Keep lane. <answer>(1.23, -0.45), (2.00, 0.10)</answer>"
    ids = tok.encode(response, add_special_tokens=False) + [tok.convert_tokens_to_ids("<|im_end|>")]
    text, offsets = M.response_offsets(tok, ids)
    assert text == response and offsets.shape == (len(ids), 2)
    assert offsets[-1].tolist() == [len(response), len(response)]  # <|im_end|>: zero width at the end
    mask = answer_token_mask(offsets, answer_span(text))
    picked = "".join(text[s:e] for (s, e), m in zip(offsets.tolist(), mask.tolist()) if m)
    # By hand: "Keep lane. <answer>" is 19 characters, the content runs to the "</answer>" at 46.
    assert answer_span(text) == (19, 46)
    assert picked == "(1.23, -0.45), (2.00, 0.10)"
    first = mask.tolist().index(True)
    assert tok.decode([ids[first - 1]]) == "<answer>" and not mask[:first].any()
    assert not mask[-2:].any()  # </answer> and <|im_end|>


def test_response_offsets_split_characters(loaded):
    tok = loaded[1].tokenizer
    # "é" (2 UTF-8 bytes) and "𝄞" (4 bytes) are not in the corpus: one byte token each.
    ids = tok.encode("é<answer>𝄞</answer>", add_special_tokens=False)
    text, offsets = M.response_offsets(tok, ids)
    assert text == "é<answer>𝄞</answer>"
    assert offsets.tolist() == [[0, 1], [0, 1], [1, 9], [9, 10], [9, 10], [9, 10], [9, 10], [10, 19]]
    assert answer_token_mask(offsets, answer_span(text)).tolist() == [False] * 3 + [True] * 4 + [False]
    # Cut off inside "é": the lone lead byte decodes to U+FFFD and keeps its character slot.
    text, offsets = M.response_offsets(tok, tok.encode("ab", add_special_tokens=False) + ids[:1])
    assert text == "ab\ufffd" and offsets[-1].tolist() == [2, 3]
    assert M.response_offsets(tok, [])[1].shape == (0, 2)


def test_response_offsets_on_sampled_garbage(loaded):
    """Random ids (stray UTF-8 bytes, specials anywhere): the text is the tokenizer's own decode
    and the distinct token ranges tile it from 0 to its end without gaps or overlaps."""
    tok = loaded[1].tokenizer
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        ids = torch.randint(0, len(tok), (200,), generator=gen)
        text, offsets = M.response_offsets(tok, ids)
        assert text == tok.decode(ids, skip_special_tokens=True)
        ranges = sorted({(s, e) for s, e in offsets.tolist() if e > s})
        assert ranges[0][0] == 0 and ranges[-1][1] == len(text)
        assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))


def test_privileged_ids_and_leak_guard(loaded):
    processor = loaded[1]
    priv_ids = M.privileged_token_ids(processor.tokenizer)
    assert len(priv_ids) == 2
    student = student_messages("Predict.", image=_image(50))
    teacher = teacher_messages(student, FUTURE)
    s_ids = M.chat_inputs(processor, [student])["input_ids"]
    t_batch = M.chat_inputs(processor, [teacher], return_texts=True, privileged=True)
    assert "Predict.<priv>(1.00, 0.00), (2.00, 0.10)" in t_batch["texts"][0]
    t_ids = t_batch["input_ids"]
    assert all(len(seq) == 1 and int((t_ids == seq[0]).sum()) == 1 for seq in priv_ids)
    assert_no_leak(student, token_ids=s_ids, privileged_token_ids=priv_ids)
    with pytest.raises(PrivilegedLeakError):
        assert_no_leak(None, token_ids=t_ids, privileged_token_ids=priv_ids)
    with pytest.raises(PrivilegedLeakError, match="<priv>"):  # the teacher's c^T as a student input
        M.chat_inputs(processor, [teacher])
    # the early check reads contents, not role labels; the template renders the role: caught there
    odd_role = [{"role": "user<priv>", "content": [{"type": "text", "text": "Predict."}]}]
    with pytest.raises(PrivilegedLeakError, match="student prompt 1 as the model receives it"):
        M.chat_inputs(processor, [student, odd_role])


def test_real_qwen_layout_directory_loads(tiny, tmp_path):
    """A directory laid out like Qwen2.5-VL-3B-Instruct's: Qwen2Tokenizer, a legacy
    preprocessor_config.json, chat_template.json and a video config that must be skipped."""
    src, _, built_proc = tiny
    dst = tmp_path / "qwen_like"
    shutil.copytree(src, dst)
    (dst / "processor_config.json").unlink()
    (dst / "chat_template.jinja").unlink()
    tok_cfg = json.loads((dst / "tokenizer_config.json").read_text())
    tok_cfg.update(tokenizer_class="Qwen2Tokenizer", processor_class="Qwen2_5_VLProcessor", padding_side="right")
    (dst / "tokenizer_config.json").write_text(json.dumps(tok_cfg))
    clip = {"image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711]}
    (dst / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "min_pixels": 3136,
                "max_pixels": 12845056,
                "patch_size": 14,
                "temporal_patch_size": 2,
                "merge_size": 2,
                "image_processor_type": "Qwen2VLImageProcessor",
                "processor_class": "Qwen2_5_VLProcessor",
                **clip,
            }
        )
    )
    (dst / "video_preprocessor_config.json").write_text(
        json.dumps({"video_processor_type": "Qwen2VLVideoProcessor", "processor_class": "Qwen2_5_VLProcessor"})
    )
    (dst / "chat_template.json").write_text(json.dumps({"chat_template": M.CHAT_TEMPLATE}))

    model, processor = M.load_model_and_processor(dst, dtype="float32")
    assert type(processor.tokenizer).__name__ == "Qwen2Tokenizer"
    assert processor.tokenizer.padding_side == "left"
    sample = "v=3.25 <answer>(1.23, -0.45)</answer> <priv>x</priv><|im_end|>"
    assert processor.tokenizer.encode(sample) == built_proc.tokenizer.encode(sample)
    big = [student_messages("Predict.", image=_image(60, size=224))]
    # 224x224 under the directory's budget: 16x16 patches -> 64 tokens; capped at 112*112 px: 16 tokens.
    assert M.chat_inputs(processor, big)["image_grid_thw"].tolist() == [[1, 16, 16]]
    _, capped = M.load_model_and_processor(dst, max_pixels=112 * 112)
    assert M.chat_inputs(capped, big)["image_grid_thw"].tolist() == [[1, 8, 8]]
    with torch.no_grad():
        assert torch.isfinite(model(**M.chat_inputs(capped, big)).logits).all()


def test_bad_inputs(tmp_path, tiny):
    with pytest.raises(ValueError, match="config.json"):
        M.load_model_and_processor(tmp_path)
    with pytest.raises(ValueError, match="dtype 'nn'"):
        M.load_model_and_processor(tiny[0], dtype="nn")
    with pytest.raises(ValueError, match="corpus"):
        T.build_tiny_model(tmp_path / "x", [])
    with pytest.raises(ValueError, match="hidden"):
        T.build_tiny_model(tmp_path / "y", _corpus(20), hidden=130)
    with pytest.raises(ValueError, match="messages_list"):
        M.chat_inputs(None, [])


def test_broken_model_dirs_are_one_error_naming_the_file_before_any_model_is_built(tiny, tmp_path, monkeypatch):
    """Issue 22, case 4: another architecture, missing tokenizer files, a cut or damaged safetensors
    file: each refused from the files (the model class is never reached), naming the file."""

    def built(*args, **kwargs):
        raise AssertionError("the model was built before the directory was checked")

    import transformers

    monkeypatch.setattr(transformers.Qwen2_5_VLForConditionalGeneration, "from_pretrained", built)

    def copy(name):
        return shutil.copytree(tiny[0], tmp_path / name)

    other = copy("llama")
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(
        json.dumps({**config, "model_type": "llama", "architectures": ["LlamaForCausalLM"]})
    )
    with pytest.raises(
        ValueError,
        match=rf"{other / 'config.json'}: model_type 'llama' \(architectures "
        r"\['LlamaForCausalLM'\]\) is not Qwen2.5-VL",
    ):
        M.load_model_and_processor(other)
    no_tok = copy("no_tokenizer")
    (no_tok / "tokenizer.json").unlink()
    (no_tok / "tokenizer_config.json").unlink()
    with pytest.raises(ValueError, match=rf"{no_tok}: tokenizer files missing: tokenizer_config.json, tokenizer.json"):
        M.load_model_and_processor(no_tok)
    cut = copy("cut")
    weights = cut / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1000])
    with pytest.raises(ValueError, match=rf"{weights}: truncated: its tensors end at byte \d+, the file has \d+"):
        M.load_model_and_processor(cut)
    weights.write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError, match=rf"{weights}: not a readable safetensors file \(header length"):
        M.load_model_and_processor(cut)
    weights.write_bytes((10).to_bytes(8, "little") + b"not json!!" + b"\0" * 16)
    with pytest.raises(ValueError, match=rf"{weights}: unreadable safetensors header"):
        M.load_model_and_processor(cut)
    empty = copy("no_weights")
    (empty / "model.safetensors").unlink()
    with pytest.raises(ValueError, match=rf"{empty}: no weights"):
        M.load_model_and_processor(empty)
    diverged = copy("diverged")  # one NaN tensor, as a run at lr 1e30 saved it before the finite guard
    from safetensors.torch import load_file, save_file

    tensors = load_file(diverged / "model.safetensors")
    key = sorted(tensors)[3]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[:2] = float("nan")
    save_file(tensors, diverged / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(
        ValueError,
        match=rf"{diverged / 'model.safetensors'}: tensor {re.escape(key)} holds 2 "
        r"non-finite \(NaN/inf\) values of \d+: not a usable model",
    ):
        M.load_model_and_processor(diverged)
    M.check_model_dir(tiny[0])  # the intact directory passes


def test_images_pil_refuses_name_the_file(tmp_path, monkeypatch, loaded):
    from recipe.fire_vla.files import open_rgb

    big = tmp_path / "big.png"
    Image.new("RGB", (64, 64)).save(big)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # 4096 pixels > 2 x the limit: PIL's bomb error
    with pytest.raises(ValueError, match=rf"image {big}: DecompressionBombError"):
        open_rgb(big)
    text = tmp_path / "not_an_image.png"
    text.write_text("hello")
    with pytest.raises(ValueError, match=rf"image {text}: UnidentifiedImageError"):
        M.chat_inputs(loaded[1], [student_messages("go", image=str(text))])
    with pytest.raises(FileNotFoundError):
        open_rgb(tmp_path / "missing.png")
