"""Loading a Qwen2.5-VL HF directory by path (the tiny one of :mod:`.tiny_model` or a real one),
chat inputs under the leak guard, and response token offsets.

Nothing here downloads: every load is ``local_files_only=True``. The stock
``Qwen2_5_VLProcessor`` needs torchvision for its video processor and ``AutoProcessor`` then
silently returns only the tokenizer (docs/design.md, "Facts measured"), so the project loads every
directory through :class:`ImageOnlyQwen2_5_VLProcessor` (no video part, PIL image processor),
picked here by name, never through the class a directory saves. What it writes is the stock
layout (:func:`save_processor`), so ``AutoProcessor``, vLLM and verl read it as Qwen2.5-VL.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from PIL import Image
from transformers import AutoTokenizer, Qwen2_5_VLProcessor, Qwen2VLImageProcessorPil

from fire_plugin.privileged import PRIV_MARKERS, PrivilegedLeakError, assert_no_leak

from ...files import atomic_write_json, open_rgb, read_json

# Qwen2.5-VL's special tokens, in its order. The vision ones must be single tokens: the
# processor expands <|image_pad|> and the model finds image positions by its id.
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
DEFAULT_SYSTEM = "You are a helpful assistant."

# Same rendering as Qwen2.5-VL's own template for text and image parts: a default system turn
# when the first message is not one, each image part -> <|vision_start|><|image_pad|><|vision_end|>,
# text parts concatenated, and an opening assistant turn for add_generation_prompt.
CHAT_TEMPLATE = (
    # No whitespace control ("{%-"): it would also eat the newlines that are part of the format.
    "{% for m in messages %}"
    "{% if loop.first and m['role'] != 'system' %}"
    "<|im_start|>system\n" + DEFAULT_SYSTEM + "<|im_end|>\n"
    "{% endif %}"
    "<|im_start|>{{ m['role'] }}\n"
    "{% if m['content'] is string %}{{ m['content'] }}"
    "{% else %}{% for part in m['content'] %}"
    "{% if part['type'] == 'image' or 'image' in part or 'image_url' in part %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif 'text' in part %}{{ part['text'] }}"
    "{% endif %}"
    "{% endfor %}{% endif %}"
    "<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


class ImageOnlyQwen2_5_VLProcessor(Qwen2_5_VLProcessor):
    """``Qwen2_5_VLProcessor`` without the video processor (so no torchvision).

    The sub-processors are read off ``__init__``'s signature, so leaving ``video_processor``
    out is what removes it from loading and saving.
    """

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)


# The names a stock Qwen2.5-VL directory carries; AutoProcessor (and so vLLM and verl) builds the
# processor from them, and the stock processor refuses a directory without a video processor.
STANDARD_PROCESSOR_CLASS = "Qwen2_5_VLProcessor"
STANDARD_VIDEO_PROCESSOR = "Qwen2VLVideoProcessor"


def save_processor(processor, out_dir) -> None:
    """Save ``processor`` as a stock Qwen2.5-VL processor directory.

    ``save_pretrained`` writes the class it was called on (``ImageOnlyQwen2_5_VLProcessor``),
    which no other tool knows, and no video part. Both config files then name
    ``Qwen2_5_VLProcessor``, and ``processor_config.json`` gains the video processor entry the
    stock class needs, with the image processor's patch, merge, pixel and normalisation settings
    (video is never used here; the entry exists so that the stock class loads). Anything else
    (a text model's tokenizer) is saved as it is.
    """
    out = Path(out_dir)
    processor.save_pretrained(out)
    if not isinstance(processor, Qwen2_5_VLProcessor):
        return
    config = read_json(out / "processor_config.json")
    image = config.get("image_processor")
    if not isinstance(image, dict):
        raise ValueError(f"save_processor: {out / 'processor_config.json'} has no image_processor entry")
    video = {k: v for k, v in image.items() if k != "image_processor_type"}
    config.setdefault("video_processor", {**video, "video_processor_type": STANDARD_VIDEO_PROCESSOR})
    config["processor_class"] = STANDARD_PROCESSOR_CLASS
    atomic_write_json(out / "processor_config.json", config)
    tokenizer_config = out / "tokenizer_config.json"
    if tokenizer_config.is_file():
        config = read_json(tokenizer_config)
        config["processor_class"] = STANDARD_PROCESSOR_CLASS
        atomic_write_json(tokenizer_config, config)


def load_tokenizer(path):
    """The tokenizer of a local model directory, left-padded, ``<|endoftext|>`` as pad if unset."""
    tokenizer = AutoTokenizer.from_pretrained(_local_dir(path), local_files_only=True)
    tokenizer.padding_side = "left"
    if tokenizer.pad_token is None:
        tokenizer.pad_token = "<|endoftext|>"
    return tokenizer


def load_processor(path, max_pixels: int | None = None, min_pixels: int | None = None) -> ImageOnlyQwen2_5_VLProcessor:
    """Image-only processor from a local directory (tiny or real Qwen2.5-VL); never downloads.

    ``max_pixels``/``min_pixels`` override the directory's image budget (the paper: 196,608).
    """
    path = _local_dir(path)
    pixel_overrides = {k: v for k, v in (("max_pixels", max_pixels), ("min_pixels", min_pixels)) if v is not None}
    image_processor = Qwen2VLImageProcessorPil.from_pretrained(path, local_files_only=True, **pixel_overrides)
    tokenizer = load_tokenizer(path)
    processor = ImageOnlyQwen2_5_VLProcessor.from_pretrained(
        path, local_files_only=True, image_processor=image_processor, tokenizer=tokenizer
    )
    if processor.chat_template is None:
        processor.chat_template = tokenizer.chat_template or CHAT_TEMPLATE
    return processor


def load_model_and_processor(
    path,
    dtype: torch.dtype | str | None = None,
    device: str | torch.device = "cpu",
    max_pixels: int | None = None,
    min_pixels: int | None = None,
):
    """``(model, processor)`` from a local Qwen2.5-VL HF directory (the tiny one or a real one),
    checked first (:func:`check_model_dir`).

    ``dtype=None`` keeps the dtype stored in the checkpoint's config (float32 for the tiny model).
    """
    path = check_model_dir(path)
    if isinstance(dtype, str) and dtype != "auto":
        name, dtype = dtype, getattr(torch, dtype, None)
        if not isinstance(dtype, torch.dtype):
            raise ValueError(f"load_model_and_processor: unknown dtype {name!r} for {path}")
    # the model class here, not at the top: a job's driver reads prompts and tokens with this
    # module and never builds a model, so Qwen2.5-VL's modeling module is its workers' import only
    from transformers import Qwen2_5_VLForConditionalGeneration

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        path, local_files_only=True, dtype=dtype if dtype is not None else "auto"
    )
    model.to(device)
    return model, load_processor(path, max_pixels=max_pixels, min_pixels=min_pixels)


def is_checkpointing(model) -> bool:
    """Whether a block of ``model`` recomputes its activations in backward: transformers 5.27's
    ``is_activation_checkpointing``, or ``is_gradient_checkpointing`` before it (the engines venv's
    5.10; 5.27 still has it, with a FutureWarning on every read)."""
    new = hasattr(type(model), "is_activation_checkpointing")
    return bool(getattr(model, "is_activation_checkpointing" if new else "is_gradient_checkpointing", False))


@contextmanager
def routed_attention(model, name: str) -> Iterator[None]:
    """Inside the block the text attention of ``model`` runs transformers' ``AttentionInterface``
    entry ``name`` (the text config's ``_attn_implementation``, read at every forward); restored
    after it, also on an exception, so it is never saved with the model."""
    config = model.config.get_text_config()
    before, config._attn_implementation = config._attn_implementation, name
    try:
        yield
    finally:
        config._attn_implementation = before


def _local_dir(path) -> str:
    if not os.path.isfile(os.path.join(os.fspath(path), "config.json")):
        raise ValueError(f"not a local Hugging Face model directory (no config.json): {path}")
    return os.fspath(path)


MODEL_TYPE = "qwen2_5_vl"


def check_model_dir(path) -> str:
    """``path`` as a Qwen2.5-VL directory, checked from its files before anything is built: ``config.json`` names the Qwen2.5-VL architecture (another one would build a
    default-size vision tower before transformers refuses the weights), the tokenizer files are
    there (without them a one-token tokenizer loads silently) and every safetensors file's header
    reads and covers its tensors, and every tensor is finite (a diverged run's NaN weights would
    otherwise load and fail only in sampling, as torch's "probability tensor contains ... nan").
    Each problem is one ValueError naming the directory or the file (and the tensor)."""
    path = _local_dir(path)
    config_file = os.path.join(path, "config.json")
    config = read_json(config_file)
    if config.get("model_type") != MODEL_TYPE:
        raise ValueError(
            f"{config_file}: model_type {config.get('model_type')!r} (architectures "
            f"{config.get('architectures')}) is not Qwen2.5-VL ({MODEL_TYPE!r})"
        )
    has = lambda name: os.path.isfile(os.path.join(path, name))  # noqa: E731
    missing = [name for name in ("tokenizer_config.json",) if not has(name)]
    if not (has("tokenizer.json") or (has("vocab.json") and has("merges.txt"))):
        missing.append("tokenizer.json (or vocab.json + merges.txt)")
    if missing:
        raise ValueError(f"{path}: tokenizer files missing: {', '.join(missing)}")
    weights = sorted(name for name in os.listdir(path) if name.endswith(".safetensors"))
    if not weights:
        raise ValueError(f"{path}: no weights (*.safetensors)")
    for name in weights:
        check_safetensors_header(os.path.join(path, name))
    for name in weights:
        check_finite_tensors(os.path.join(path, name))
    return path


def check_finite_tensors(file) -> None:
    """Every tensor of a safetensors ``file`` finite, read one at a time (memory-mapped: one pass over
    the file, seconds for a 3B model, whose pages the load that follows then reads from the cache)."""
    from safetensors import safe_open

    with safe_open(file, framework="pt") as f:
        for key in f.keys():
            tensor = f.get_tensor(key)
            if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                bad = int((~torch.isfinite(tensor)).sum())
                raise ValueError(
                    f"{file}: tensor {key} holds {bad} non-finite (NaN/inf) values of "
                    f"{tensor.numel()}: not a usable model (a diverged run or a damaged file)"
                )


def check_safetensors_header(file) -> None:
    """The safetensors layout: an 8-byte little-endian header length, that many bytes of JSON, then
    the tensor data, whose offsets the header gives. A cut or damaged file: one ValueError naming it."""
    size = os.path.getsize(file)
    with open(file, "rb") as f:
        head = f.read(8)
        length = int.from_bytes(head, "little") if len(head) == 8 else -1
        if not 0 < length <= size - 8:
            raise ValueError(
                f"{file}: not a readable safetensors file (header length {length}, file size {size} bytes)"
            )
        try:
            header = json.loads(f.read(length))
        except ValueError as err:
            raise ValueError(f"{file}: unreadable safetensors header ({err})") from None
    ends = [
        entry["data_offsets"][1]
        for key, entry in header.items()
        if key != "__metadata__" and isinstance(entry, dict) and "data_offsets" in entry
    ]
    if max(ends, default=0) > size - 8 - length:
        raise ValueError(f"{file}: truncated: its tensors end at byte {8 + length + max(ends)}, the file has {size}")


def _images_of(messages: Sequence[dict]) -> list:
    images = []
    for message in messages:
        content = message.get("content")
        if isinstance(content, str) or content is None:
            continue
        for part in content:
            if "image_url" in part:
                raise ValueError("chat_inputs: image_url parts are not fetched; pass a PIL image or a local path")
            if part.get("type") == "image" or "image" in part:
                image = part.get("image")
                if isinstance(image, (str, os.PathLike)):
                    image = open_rgb(image)
                if not isinstance(image, Image.Image):
                    raise ValueError(
                        f"chat_inputs: an image part holds {type(image).__name__}, expected a PIL image or a path"
                    )
                images.append(image)
    return images


def chat_inputs(
    processor,
    messages_list: Sequence[Sequence[dict]],
    add_generation_prompt: bool = True,
    return_texts: bool = False,
    forbidden: Sequence[Sequence[str]] | None = None,
    privileged: bool = False,
) -> dict:
    """Left-padded model inputs for a batch of chat message lists (images as PIL or paths).

    Returns ``input_ids``, ``attention_mask``, ``pixel_values``, ``image_grid_thw`` and
    ``mm_token_type_ids`` (needed by Qwen2.5-VL's 3D rotary positions; extend it with zeros
    when appending response tokens). ``return_texts`` adds the rendered prompts under ``"texts"``.
    Every batch is a student input and goes through :func:`assert_student_inputs` (``forbidden``:
    per prompt, extra content it must not hold, e.g. ``forbidden_content(sample.future)``), except
    the teacher's privileged context ``c^T`` (``privileged=True``).
    """
    if not messages_list:
        raise ValueError("chat_inputs: messages_list is empty")
    if forbidden is not None and len(forbidden) != len(messages_list):
        raise ValueError(f"chat_inputs: {len(forbidden)} forbidden lists for {len(messages_list)} prompts")
    if not privileged:  # the early, cheap check on the messages
        for i, messages in enumerate(messages_list):
            assert_no_leak(messages, forbidden=forbidden[i] if forbidden is not None else ())
    texts = [
        processor.apply_chat_template(list(m), tokenize=False, add_generation_prompt=add_generation_prompt)
        for m in messages_list
    ]
    images = [img for m in messages_list for img in _images_of(m)]
    processor.tokenizer.padding_side = "left"
    batch = processor(text=texts, images=images or None, padding=True, return_tensors="pt")
    if not privileged:
        assert_student_inputs(processor.tokenizer, texts, batch["input_ids"], batch["attention_mask"], forbidden)
    out = dict(batch)
    if return_texts:
        out["texts"] = texts
    return out


def assert_student_inputs(
    tokenizer, texts: Sequence[str], input_ids, attention_mask=None, forbidden: Sequence[Sequence[str]] | None = None
) -> None:
    """The leak guard on what the model receives: per prompt, the rendered text, the token ids
    against the markers' id sequences (:func:`privileged_token_ids`) and the ids decoded back to
    text (in context a tokenizer may merge a marker's edges with its neighbours: Qwen2.5 reads
    ``.<priv>(`` as ``.<``, ``priv``, ``>(``). Forbidden: the markers and ``forbidden[i]``."""
    marker_ids = privileged_token_ids(tokenizer)
    for i, text in enumerate(texts):
        extra = tuple(forbidden[i]) if forbidden is not None else ()
        ids = input_ids[i] if attention_mask is None else input_ids[i][attention_mask[i].bool()]
        try:
            assert_no_leak(text, token_ids=ids, privileged_token_ids=marker_ids, forbidden=extra)
            assert_no_leak(tokenizer.decode(ids.tolist(), skip_special_tokens=False), forbidden=extra)
        except PrivilegedLeakError as e:
            raise PrivilegedLeakError(f"student prompt {i} as the model receives it: {e}") from None


def _decode_piece(tokenizer, ids: list[int], start: int, context: int | None) -> tuple[str, bool]:
    """``(piece, complete)``: the text ``ids[start:]`` add after ``ids[:start]``; ``complete`` is
    False while the piece ends inside a UTF-8 character (it then ends with U+FFFD) or the
    window's decode is not an extension of its prefix's.

    Decodes a short window (``context`` tokens before ``start``; all of them when None) so the
    cost stays linear in the response length; the caller checks the result against a full decode.
    """
    lo = 0 if context is None else max(0, start - context)
    base = tokenizer.decode(ids[lo:start], skip_special_tokens=False, clean_up_tokenization_spaces=False)
    full = tokenizer.decode(ids[lo:], skip_special_tokens=False, clean_up_tokenization_spaces=False)
    if not full.startswith(base):
        return "", False
    piece = full[len(base) :]
    return piece, not piece.endswith("\ufffd")


def _offsets(tokenizer, ids: list[int], special: set[int], context: int | None):
    text, offsets = "", []
    kept: list[int] = []  # the non-special ids so far
    pending: list[int] = []  # positions (in ids) of kept tokens still waiting for a whole character
    last_kept = max((i for i, t in enumerate(ids) if t not in special), default=-1)
    for i, tid in enumerate(ids):
        if tid in special:
            offsets.append((len(text), len(text)))
            continue
        kept.append(tid)
        pending.append(i)
        offsets.append(None)
        piece, complete = _decode_piece(tokenizer, kept, len(kept) - len(pending), context)
        if not complete and i < last_kept:
            continue
        if not complete:  # the response ends inside a character: keep its U+FFFD
            full = tokenizer.decode(kept, skip_special_tokens=False, clean_up_tokenization_spaces=False)
            piece = full[len(text) :] if full.startswith(text) else ""
        # Tokens that together make up one character all overlap it.
        for j in pending:
            offsets[j] = (len(text), len(text) + len(piece))
        text += piece
        pending = []
    return text, offsets


def response_offsets(tokenizer, response_ids) -> tuple[str, torch.Tensor]:
    """``(text, offsets[T, 2])``: the decoded response and each token's character range in it.

    Special tokens (``<|im_end|>``, padding) are left out of the text and get zero-width
    offsets; byte-level tokens that split a UTF-8 character all get that character's range.
    Feed ``offsets`` and ``answer_span(text)`` to ``fire_plugin.trajectory.answer_token_mask``.
    """
    ids = response_ids.tolist() if hasattr(response_ids, "tolist") else list(response_ids)
    if ids and isinstance(ids[0], list):
        raise ValueError("response_offsets: response_ids must be one 1-D sequence of token ids")
    ids = [int(i) for i in ids]
    special = _special_ids(tokenizer)
    kept = [i for i in ids if i not in special]
    reference = tokenizer.decode(kept, skip_special_tokens=False, clean_up_tokenization_spaces=False)
    text, offsets = _offsets(tokenizer, ids, special, context=4)
    if text != reference:  # a tokenizer whose decode is not additive over short windows
        text, offsets = _offsets(tokenizer, ids, special, context=None)
    off = torch.tensor(offsets, dtype=torch.long).reshape(len(ids), 2)
    if text != reference:
        # Decode is not prefix-stable (not the byte-level BPE of Qwen): keep the reference text
        # and clip the offsets into it; they are then approximate.
        text, off = reference, off.clamp(max=len(reference))
    return text, off


def _special_ids(tokenizer) -> set[int]:
    """Ids that ``decode(skip_special_tokens=True)`` drops: the named special tokens and every
    added token flagged special (a real Qwen tokenizer has some of the latter only)."""
    ids = set(tokenizer.all_special_ids)
    ids.update(i for i, tok in tokenizer.added_tokens_decoder.items() if tok.special)
    return ids


def privileged_token_ids(tokenizer) -> tuple[tuple[int, ...], ...]:
    """The token-id sequences of ``<priv>`` and ``</priv>``, each encoded alone: one added token
    each in the tiny tokenizer, ``<`` ``priv`` ``>`` = (27, 11887, 29) and (522, 11887, 29) in
    Qwen2.5's. Context can change a marker's edge tokens, so the guard also decodes the ids."""
    return tuple(tuple(int(i) for i in tokenizer.encode(marker, add_special_tokens=False)) for marker in PRIV_MARKERS)


def generation_eos_ids(tokenizer) -> list[int]:
    """Token ids that end a response: ``<|im_end|>`` and ``<|endoftext|>`` where present."""
    ids = [tokenizer.convert_tokens_to_ids(t) for t in ("<|im_end|>", "<|endoftext|>")]
    return [i for i in ids if isinstance(i, int) and i != tokenizer.unk_token_id]


def describe(model: Any) -> dict:
    """Small summary for logs: class, parameter count, dtype."""
    n_params = sum(p.numel() for p in model.parameters())
    return {"class": type(model).__name__, "parameters": n_params, "dtype": str(next(model.parameters()).dtype)}
