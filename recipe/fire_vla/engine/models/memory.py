"""The GPU memory plan of a job, checked at start-up before any worker starts (docs/vllm.md).

Rank 0's GPU is the fullest: it holds its share of the trained state, the whole frozen teacher
(place_roles puts the teacher there) and, with ``rollout.backend=vllm``, the engine's share. vLLM
starts only when ``gpu_memory_utilization`` x the GPU is still free, so that share adds to the rest
even where the engine sleeps during the update (it wakes for every rollout while the actor's
state stays resident). The plan counts parameters from the checkpoint's safetensors headers, so
nothing is loaded to make it. Activations are counted from the model's shape (``config.json``) and
the micro-batch at its configured limits (:func:`activation_bytes`).
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

GIB = 2**30
# fp32 master weights 4 + fp32 gradients 4 + AdamW's two fp32 moments 8, sharded over the ranks by FSDP2
TRAINED_BYTES_PER_PARAM = 16
TEACHER_BYTES_PER_PARAM = 2  # the frozen teacher in bf16, whole on rank 0's GPU
# kept free for what the plan does not itemise: the layer FSDP2 gathers, the CUDA context, the
# allocator's fragmentation
HEADROOM = 0.10
COMPUTE_BYTES = 2  # bf16 activations on GPUs
PATCH_PIXELS = 14 * 14  # Qwen2.5-VL's vision patch


@dataclass(frozen=True)
class ModelShape:
    """What the activation count needs of a Qwen2.5-VL ``config.json``."""

    hidden: int
    kv_hidden: int  # key/value heads x head size
    intermediate: int
    layers: int
    vocab: int
    vision_hidden: int
    vision_intermediate: int
    vision_layers: int

    @classmethod
    def of(cls, model_dir) -> ModelShape:
        config = json.loads((Path(model_dir) / "config.json").read_text())
        text, vision = config.get("text_config") or config, config["vision_config"]
        head = text.get("head_dim") or text["hidden_size"] // text["num_attention_heads"]
        return cls(
            hidden=text["hidden_size"],
            kv_hidden=text["num_key_value_heads"] * head,
            intermediate=text["intermediate_size"],
            layers=text["num_hidden_layers"],
            vocab=text.get("vocab_size") or config["vocab_size"],
            vision_hidden=vision["hidden_size"],
            vision_intermediate=vision["intermediate_size"],
            vision_layers=vision["depth"],
        )


def layer_activation_bytes(hidden: int, kv_hidden: int, intermediate: int) -> int:
    """Bytes one token keeps for the backward pass in one pre-norm SwiGLU transformer block (bf16,
    fused attention, so no token x token scores): each RMSNorm its bf16 input and fp32 upcast (6h
    each), the q/k/v and gate/up projections' inputs (2h each), q and k before and after the
    rotary (4h + 4kv), v (2kv), the attention output (2h), gate, up, SiLU(gate) and their product
    (8i): 22h + 6kv + 8i. The vision tower's blocks have the same layout (kv = h)."""
    return 22 * hidden + 6 * kv_hidden + 8 * intermediate


def activation_bytes(
    shape: ModelShape,
    samples: int,
    tokens_per_sample: int,
    response_tokens: int,
    pixels_per_image: int,
    checkpointing: bool,
) -> float:
    """Peak activation bytes of one micro-batch's forward and backward (``samples`` sequences of
    ``tokens_per_sample`` tokens, one image of ``pixels_per_image`` each).

    Without checkpointing every block keeps :func:`layer_activation_bytes` per token; with it each
    block keeps only its input (2h per token) and one block at a time recomputes the rest. The
    logits of the response tokens cost 12 bytes per vocabulary entry: the fp32 logits, their
    log-softmax and the PSD term's softmax."""

    def tower(tokens: int, hidden: int, kv: int, inter: int, layers: int) -> float:
        per_layer = layer_activation_bytes(hidden, kv, inter)
        kept = COMPUTE_BYTES * hidden * layers + per_layer if checkpointing else per_layer * layers
        return tokens * kept

    text = tower(samples * tokens_per_sample, shape.hidden, shape.kv_hidden, shape.intermediate, shape.layers)
    patches = samples * (pixels_per_image // PATCH_PIXELS)
    vision = tower(patches, shape.vision_hidden, shape.vision_hidden, shape.vision_intermediate, shape.vision_layers)
    return text + vision + 12.0 * samples * response_tokens * shape.vocab


def count_parameters(model_dir) -> int:
    """Parameters of a local HF directory, from its safetensors headers (no tensor is read)."""
    from safetensors import safe_open

    files = sorted(Path(model_dir).glob("*.safetensors"))
    if not files:
        raise ValueError(f"no *.safetensors in {model_dir}: cannot size the model for the memory plan")
    total = 0
    for path in files:
        with safe_open(os.fspath(path), framework="pt") as f:
            for name in f.keys():
                shape = f.get_slice(name).get_shape()
                count = 1
                for dim in shape:
                    count *= int(dim)
                total += count
    return total


def rank0_plan(
    params: int, world_size: int, gpu_bytes: int, with_teacher: bool, vllm_share: float = 0.0, activations: float = 0.0
) -> dict[str, float]:
    """Bytes on rank 0's GPU at its peak, by holder: ``actor`` (trained state / ranks),
    ``activations`` (one micro-batch's, :func:`activation_bytes`), ``teacher``, ``vllm``
    (``vllm_share`` x the GPU), ``headroom`` (:data:`HEADROOM` x the GPU)."""
    if params <= 0 or world_size < 1 or gpu_bytes <= 0 or not 0 <= vllm_share < 1 or activations < 0:
        raise ValueError(
            f"rank0_plan: bad inputs params={params} world_size={world_size} gpu_bytes={gpu_bytes} "
            f"vllm_share={vllm_share} activations={activations}"
        )
    return {
        "actor": TRAINED_BYTES_PER_PARAM * params / world_size,
        "activations": float(activations),
        "teacher": TEACHER_BYTES_PER_PARAM * params if with_teacher else 0.0,
        "vllm": vllm_share * gpu_bytes,
        "headroom": HEADROOM * gpu_bytes,
    }


def check_plan(plan: dict[str, float], gpu_bytes: int, where: str) -> None:
    """One error naming each holder in GiB and the knobs that shrink the plan, when it does not fit."""
    total = sum(plan.values())
    if total <= gpu_bytes:
        return
    parts = ", ".join(f"{name} {value / GIB:.1f}" for name, value in plan.items())
    raise ValueError(
        f"GPU memory plan: rank 0 needs {total / GIB:.1f} GiB ({parts}) of its {gpu_bytes / GIB:.1f} GiB "
        f"for {where}; raise trainer.world_size, set trainer.gradient_checkpointing=true, lower "
        "trainer.micro_batch_size or rollout.gpu_memory_utilization, or use rollout.backend=hf "
        "(docs/vllm.md, GPU memory)"
    )


def gpu_total_bytes() -> int | None:
    """GPU 0's memory from ``nvidia-smi`` (the driver process keeps CUDA uninitialised: a CUDA
    context here would take memory from rank 0's GPU); None where it cannot tell."""
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=memory.total", "--format=csv,noheader,nounits", "-i", "0"],
            capture_output=True,
            text=True,
            timeout=30,
            check=True,
        ).stdout
        return int(float(out.strip().splitlines()[0])) * 2**20
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return None


def job_activation_bytes(cfg, model_path) -> float:
    """:func:`activation_bytes` of a job's micro-batch at its limits: ``trainer.micro_batch_size``
    sequences of ``data.max_prompt_tokens`` (image tokens included) + ``rollout.max_response_tokens``,
    one image of ``model.max_pixels`` each, ``trainer.gradient_checkpointing``."""
    response = cfg.rollout.max_response_tokens
    return activation_bytes(
        ModelShape.of(model_path),
        cfg.trainer.micro_batch_size,
        cfg.data.max_prompt_tokens + response,
        response,
        cfg.model.max_pixels,
        cfg.trainer.gradient_checkpointing,
    )


def check_job_memory(cfg, model_path, with_teacher: bool, gpu_bytes: int | None = None) -> dict[str, float] | None:
    """The start-up check of a GPU job; returns the plan, or None where the GPU size is unknown."""
    gpu_bytes = gpu_bytes if gpu_bytes is not None else gpu_total_bytes()
    if gpu_bytes is None:
        return None
    world_size, backend = cfg.trainer.world_size, cfg.rollout.backend
    plan = rank0_plan(
        count_parameters(model_path),
        world_size,
        gpu_bytes,
        with_teacher,
        cfg.rollout.gpu_memory_utilization if backend == "vllm" else 0.0,
        job_activation_bytes(cfg, model_path),
    )
    check_plan(
        plan,
        gpu_bytes,
        f"{Path(model_path).name} at trainer.world_size={world_size}, micro_batch_size="
        f"{cfg.trainer.micro_batch_size}, gradient_checkpointing="
        f"{str(cfg.trainer.gradient_checkpointing).lower()}"
        f"{' with the teacher' if with_teacher else ''}, rollout.backend={backend}",
    )
    return plan
