"""The tiny offline Qwen2.5-VL: a BPE tokenizer trained on the task's text (Qwen's special tokens,
pre-tokenizer and chat template), a random model of a given size, saved as a real HF directory
(:func:`build_tiny_model`), which :func:`.model.load_model_and_processor` then reads like any other."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    PreTrainedTokenizerFast,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2VLImageProcessorPil,
)

from fire_plugin.privileged import PRIV_MARKERS
from fire_plugin.trajectory import CLOSE_TAG, OPEN_TAG

from .model import CHAT_TEMPLATE, QWEN_SPECIAL_TOKENS, ImageOnlyQwen2_5_VLProcessor, save_processor
from .model_card import base_card

# Single, non-special tokens in the tiny tokenizer: decode keeps them (skip_special_tokens only
# drops special ones) and the leak guard can check <priv>/</priv> by id.
TAG_TOKENS = (OPEN_TAG, CLOSE_TAG) + tuple(PRIV_MARKERS)

# Qwen2's pre-tokenizer split: single digits, letter runs, punctuation runs, whitespace.
_QWEN_SPLIT = (
    r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}|"""
    r""" ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""
)


def _train_tokenizer(corpus: Iterable[str], vocab_size: int) -> Tokenizer:
    """Byte-level BPE with Qwen2's normalizer/pre-tokenizer/decoder, trained on ``corpus``."""
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(_QWEN_SPLIT), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(QWEN_SPECIAL_TOKENS),
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    texts = [t for t in corpus if isinstance(t, str) and t]
    if not texts:
        raise ValueError("build_tiny_model: corpus must contain at least one non-empty string")
    tok.train_from_iterator(texts, trainer=trainer, length=len(texts))
    return tok


def build_tokenizer(corpus: Iterable[str], vocab_size: int = 1536) -> PreTrainedTokenizerFast:
    """The tiny tokenizer: trained BPE + Qwen special tokens + single tag tokens + chat template."""
    if not 300 <= vocab_size <= 65536:
        raise ValueError(f"build_tokenizer: vocab_size must be in [300, 65536], got {vocab_size}")
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=_train_tokenizer(corpus, vocab_size),
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        unk_token=None,
        bos_token=None,
        additional_special_tokens=[t for t in QWEN_SPECIAL_TOKENS if t not in ("<|im_end|>", "<|endoftext|>")],
        clean_up_tokenization_spaces=False,
        padding_side="left",
        model_max_length=32768,
    )
    tokenizer.add_tokens(list(TAG_TOKENS), special_tokens=False)
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


def _check_tiny_heads(hidden: int, heads: int, kv_heads: int, vision_hidden: int, vision_heads: int) -> None:
    if hidden % heads or heads % kv_heads or (hidden // heads) % 8:
        raise ValueError(
            f"tiny_config: need hidden % heads == 0, heads % kv_heads == 0 and head_dim % 8 == 0; "
            f"got hidden={hidden}, heads={heads}, kv_heads={kv_heads}"
        )
    if vision_hidden % vision_heads or (vision_hidden // vision_heads) % 4:
        raise ValueError(
            f"tiny_config: vision_hidden={vision_hidden} must split into vision_heads={vision_heads} "
            "heads with a head size divisible by 4"
        )


def _mrope_section(half: int) -> list[int]:
    # Split the rotary half-dim over (time, height, width) as Qwen2.5-VL does ([16, 24, 24] of 64):
    # a quarter for time, the rest halved. The sections must sum to head_dim / 2.
    t_part = half // 4
    return [t_part, (half - t_part) // 2, half - t_part - (half - t_part) // 2]


def tiny_config(
    tokenizer,
    hidden: int = 128,
    layers: int = 2,
    heads: int = 4,
    kv_heads: int = 2,
    intermediate: int | None = None,
    vision_depth: int = 2,
    vision_hidden: int = 64,
    vision_heads: int = 2,
    max_positions: int = 8192,
    vocab_size: int | None = None,
    tie_word_embeddings: bool = False,
) -> Qwen2_5_VLConfig:
    """A tiny ``Qwen2_5_VLConfig`` whose token ids match ``tokenizer``.

    ``vocab_size`` (default: the tokenizer's size) may pad the embedding rows past the tokenizer,
    as real Qwen2.5-VL checkpoints do (151,936 rows for 151,665 tokens)."""
    _check_tiny_heads(hidden, heads, kv_heads, vision_hidden, vision_heads)
    mrope_section = _mrope_section(hidden // heads // 2)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    if vocab_size is not None and vocab_size < len(tokenizer):
        raise ValueError(f"tiny_config: vocab_size={vocab_size} is smaller than the tokenizer ({len(tokenizer)})")
    text = dict(
        vocab_size=vocab_size or len(tokenizer),
        tie_word_embeddings=tie_word_embeddings,
        hidden_size=hidden,
        intermediate_size=intermediate or 4 * hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        num_key_value_heads=kv_heads,
        max_position_embeddings=max_positions,
        rms_norm_eps=1e-6,
        rope_parameters={"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": mrope_section},
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
    )
    vision = dict(
        depth=vision_depth,
        hidden_size=vision_hidden,
        intermediate_size=2 * vision_hidden,
        num_heads=vision_heads,
        out_hidden_size=hidden,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
        window_size=112,
        fullatt_block_indexes=[vision_depth - 1],
    )
    return Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        tie_word_embeddings=tie_word_embeddings,
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )


def build_image_processor(max_pixels: int = 112 * 112, min_pixels: int = 56 * 56) -> Qwen2VLImageProcessorPil:
    """PIL image processor (14 px patches, 2x2 merge): a 112x112 image -> 64 patches -> 16 tokens."""
    if min_pixels <= 0 or max_pixels < min_pixels:
        raise ValueError(f"build_image_processor: need 0 < min_pixels <= max_pixels, got {min_pixels}, {max_pixels}")
    return Qwen2VLImageProcessorPil(
        min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, temporal_patch_size=2, merge_size=2
    )


def build_tiny_model(
    out_dir,
    corpus: Iterable[str],
    seed: int = 0,
    vocab_size: int = 1536,
    hidden: int = 128,
    layers: int = 2,
    heads: int = 4,
    kv_heads: int = 2,
    vision_depth: int = 2,
    vision_hidden: int = 64,
    max_pixels: int = 112 * 112,
    min_pixels: int = 56 * 56,
    return_objects: bool = False,
    **config_kwargs,
):
    """Build a random tiny Qwen2.5-VL + tokenizer + processor offline and save it to ``out_dir``.

    The directory has the layout of a real HF checkpoint (config.json, model.safetensors,
    tokenizer files, processor/preprocessor configs, chat template), so
    :func:`load_model_and_processor` reads it the same way as a real Qwen2.5-VL directory.
    Returns the directory, or ``(directory, model, processor)`` with ``return_objects=True``.
    ``vocab_size`` is the BPE target; a small corpus may stop short of it, and the model's
    vocabulary is then the tokenizer's actual size.
    """
    out = Path(out_dir)
    tokenizer = build_tokenizer(corpus, vocab_size)
    config = tiny_config(
        tokenizer,
        hidden=hidden,
        layers=layers,
        heads=heads,
        kv_heads=kv_heads,
        vision_depth=vision_depth,
        vision_hidden=vision_hidden,
        **config_kwargs,
    )
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(config).to(torch.float32)
    model.generation_config.pad_token_id = config.text_config.pad_token_id
    model.generation_config.eos_token_id = [
        tokenizer.convert_tokens_to_ids("<|im_end|>"),
        tokenizer.convert_tokens_to_ids("<|endoftext|>"),
    ]
    processor = ImageOnlyQwen2_5_VLProcessor(
        image_processor=build_image_processor(max_pixels, min_pixels), tokenizer=tokenizer, chat_template=CHAT_TEMPLATE
    )
    out.mkdir(parents=True, exist_ok=True)
    sizes = {
        "parameters": f"{sum(p.numel() for p in model.parameters()):,}",
        "vocabulary": len(tokenizer),
        "text": f"hidden {hidden}, {layers} layers, {heads} heads ({kv_heads} kv)",
        "vision": f"hidden {vision_hidden}, depth {vision_depth}",
        "pixels": f"{min_pixels} to {max_pixels}",
    }
    # before config.json, whose presence marks a finished build (pipeline.prepare_base_model)
    (out / "README.md").write_text(base_card(out, seed, sizes))
    model.save_pretrained(out, safe_serialization=True)
    save_processor(processor, out)
    return (out, model, processor) if return_objects else out


def build_tiny_model_of(out_dir, corpus: Iterable[str], m) -> Path:
    """:func:`build_tiny_model` with the sizes, pixel limits and seed of a ``model`` config section
    (``model.tiny_*``, ``model.max_pixels``, ``model.min_pixels``, ``model.seed``)."""
    return build_tiny_model(
        out_dir,
        corpus,
        seed=m.seed,
        vocab_size=m.tiny_vocab_size,
        hidden=m.tiny_hidden,
        layers=m.tiny_layers,
        heads=m.tiny_heads,
        kv_heads=m.tiny_kv_heads,
        vision_depth=m.tiny_vision_depth,
        vision_hidden=m.tiny_vision_hidden,
        max_pixels=m.max_pixels,
        min_pixels=m.min_pixels,
    )
