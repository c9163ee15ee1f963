"""The GPU memory plan of a job, checked at start-up before any worker starts (docs/vllm.md).

Rank 0's GPU is the fullest: it holds its share of the trained state, the whole frozen teacher
(place_roles puts the teacher there) and, with ``rollout.backend=vllm``, the engine's share. vLLM
starts only when ``gpu_memory_utilization`` x the GPU is still free, so that share adds to the rest
even where the engine sleeps during the update (it wakes for every rollout while the actor's
state stays resident). The plan counts parameters from the checkpoint's safetensors headers, so
nothing is loaded to make it.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

GIB = 2 ** 30
# fp32 master weights 4 + fp32 gradients 4 + AdamW's two fp32 moments 8, sharded over the ranks by FSDP2
TRAINED_BYTES_PER_PARAM = 16
TEACHER_BYTES_PER_PARAM = 2          # the frozen teacher in bf16, whole on rank 0's GPU
# kept free for what the plan does not itemise: activations, the layer FSDP2 gathers, the CUDA
# context, the allocator's fragmentation
HEADROOM = 0.10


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


def rank0_plan(params: int, world_size: int, gpu_bytes: int, with_teacher: bool,
               vllm_share: float = 0.0) -> dict[str, float]:
    """Bytes on rank 0's GPU at its peak, by holder: ``actor`` (trained state / ranks),
    ``teacher``, ``vllm`` (``vllm_share`` x the GPU), ``headroom`` (:data:`HEADROOM` x the GPU)."""
    if params <= 0 or world_size < 1 or gpu_bytes <= 0 or not 0 <= vllm_share < 1:
        raise ValueError(f"rank0_plan: bad inputs params={params} world_size={world_size} gpu_bytes={gpu_bytes} "
                         f"vllm_share={vllm_share}")
    return {"actor": TRAINED_BYTES_PER_PARAM * params / world_size,
            "teacher": TEACHER_BYTES_PER_PARAM * params if with_teacher else 0.0,
            "vllm": vllm_share * gpu_bytes, "headroom": HEADROOM * gpu_bytes}


def check_plan(plan: dict[str, float], gpu_bytes: int, where: str) -> None:
    """One error naming each holder in GiB and the knobs that shrink the plan, when it does not fit."""
    total = sum(plan.values())
    if total <= gpu_bytes:
        return
    parts = ", ".join(f"{name} {value / GIB:.1f}" for name, value in plan.items())
    raise ValueError(f"GPU memory plan: rank 0 needs {total / GIB:.1f} GiB ({parts}) of its {gpu_bytes / GIB:.1f} GiB "
                     f"for {where}; raise trainer.world_size, lower rollout.gpu_memory_utilization, or use "
                     "rollout.backend=hf (docs/vllm.md, GPU memory)")


def gpu_total_bytes() -> int | None:
    """GPU 0's memory from ``nvidia-smi`` (the driver process keeps CUDA uninitialised: a CUDA
    context here would take memory from rank 0's GPU); None where it cannot tell."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=memory.total", "--format=csv,noheader,nounits", "-i", "0"],
                             capture_output=True, text=True, timeout=30, check=True).stdout
        return int(float(out.strip().splitlines()[0])) * 2 ** 20
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return None


def check_job_memory(model_path, world_size: int, with_teacher: bool, backend: str,
                     gpu_memory_utilization: float, gpu_bytes: int | None = None) -> dict[str, float] | None:
    """The start-up check of a GPU job; returns the plan, or None where the GPU size is unknown."""
    gpu_bytes = gpu_bytes if gpu_bytes is not None else gpu_total_bytes()
    if gpu_bytes is None:
        return None
    plan = rank0_plan(count_parameters(model_path), world_size, gpu_bytes, with_teacher,
                      gpu_memory_utilization if backend == "vllm" else 0.0)
    check_plan(plan, gpu_bytes, f"{Path(model_path).name} at trainer.world_size={world_size}"
                                f"{' with the teacher' if with_teacher else ''}, rollout.backend={backend}")
    return plan
