"""One decode step of a Qwen2-family text decoder in a few fused tensor ops.

At the demo's size (hidden 192, 4 layers, 32 rows) a decode step through the HF model's forward
runs about 1,400 PyTorch ops (module calls, mask building, per-projection linears, the mrope
recomposition per layer), and their dispatch, not the arithmetic, set its time: 11.3 ms a step
against a floor of about 2 ms (measured 2026-12-19, ``bench/bench_floor.py``). Here the same
arithmetic runs on the model's own weights in about 120 ops: q/k/v as one matmul, gate/up as one,
the residual adds folded into ``addmm``, one rotary application for queries and keys together, and
the rotary tables computed once per step by the model's own ``rotary_emb``.

Why not a library: vLLM on this CPU ran 0.92x of the HF sampler (docs/results.md), HF's
``generate`` cannot share a prompt's keys and values between a group's rows (shared_prompt.py),
and ``torch.compile`` of the HF step cost 20-26 s to compile for under 10%.

It reads only plain weights: under FSDP2 (sharded DTensor parameters) or for a model of another
family, :meth:`FusedDecoder.of` returns None and the caller steps the HF model
(:func:`.prefix_attention.decode_step`). Every other forward (prompt, update, teacher) is the
model's own. The fused weights are concatenated per :func:`.shared_prompt.sample` call, so they
are those of the policy that samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .prefix_attention import DecodeState

_QWEN_TEXT_MODELS = ("qwen2", "qwen2_vl_text", "qwen2_5_vl_text")


@dataclass
class _Layer:
    norm1: torch.Tensor
    qkv: torch.Tensor  # [(H + 2 KV) * D, hidden]: q, k, v projections stacked
    qkv_bias: torch.Tensor
    out: torch.Tensor  # [hidden, H * D]
    norm2: torch.Tensor
    gate_up: torch.Tensor  # [2 I, hidden]: gate, up stacked
    down: torch.Tensor  # [hidden, I]


def _language_model(model):
    core = getattr(model, "model", model)
    return getattr(core, "language_model", core)


def _plain(tensors) -> bool:
    return all(type(t) in (torch.Tensor, torch.nn.Parameter) for t in tensors)


class FusedDecoder:
    """The decode step of ``model`` (a Qwen2 / Qwen2-VL / Qwen2.5-VL causal LM, SDPA-free: attention
    is :class:`.prefix_attention.DecodeState`'s)."""

    def __init__(self, model):
        text = _language_model(model)
        config = text.config
        self.heads, self.kv_heads = config.num_attention_heads, config.num_key_value_heads
        self.head_dim = config.hidden_size // config.num_attention_heads
        self.scaling = self.head_dim**-0.5
        self.eps = config.rms_norm_eps
        self.embed, self.rotary = text.embed_tokens.weight, text.rotary_emb
        # Qwen2-VL's mrope: the channel sections taken from the temporal, height and width tables
        self.mrope_section = (getattr(config, "rope_parameters", None) or {}).get("mrope_section")
        self.norm, self.lm_head = text.norm.weight, model.lm_head.weight
        with torch.no_grad():
            self.layers = [
                _Layer(
                    layer.input_layernorm.weight,
                    torch.cat([a.q_proj.weight, a.k_proj.weight, a.v_proj.weight]),
                    torch.cat([a.q_proj.bias, a.k_proj.bias, a.v_proj.bias]),
                    a.o_proj.weight,
                    layer.post_attention_layernorm.weight,
                    torch.cat([layer.mlp.gate_proj.weight, layer.mlp.up_proj.weight]),
                    layer.mlp.down_proj.weight,
                )
                for layer in text.layers
                for a in [layer.self_attn]
            ]

    @classmethod
    def of(cls, model) -> FusedDecoder | None:
        """The fused step when ``model`` is one it computes exactly, else None: a Qwen2-family text
        decoder with SiLU MLPs, biased q/k/v and unbiased o/MLP/lm_head projections, no sliding
        window, and plain (unsharded) weights."""
        text = _language_model(model)
        config = getattr(text, "config", None)
        if getattr(config, "model_type", None) not in _QWEN_TEXT_MODELS or getattr(model, "lm_head", None) is None:
            return None
        if config.model_type != "qwen2" and not (getattr(config, "rope_parameters", None) or {}).get("mrope_section"):
            return None
        if (
            config.hidden_act != "silu"
            or getattr(config, "use_sliding_window", False)
            or config._attn_implementation != "sdpa"
        ):
            return None
        attn = [layer.self_attn for layer in text.layers]
        mlps = [layer.mlp for layer in text.layers]
        if (
            any(a.q_proj.bias is None or a.o_proj.bias is not None for a in attn)
            or any(m.gate_proj.bias is not None or m.down_proj.bias is not None for m in mlps)
            or model.lm_head.bias is not None
        ):
            return None
        return cls(model) if _plain(model.parameters()) else None

    def _rms(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The model's RMSNorm: normalised in fp32, cast back, then scaled."""
        return weight * F.rms_norm(x.float(), (x.shape[-1],), eps=self.eps).to(x.dtype)

    def _rotary(self, h: torch.Tensor, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The rotary tables ``[B, 1, D]`` at ``positions``. transformers 5.10 (the engines venv's)
        returns Qwen2-VL's tables per mrope axis (``[3, B, 1, D]``) and merges their sections in the
        attention (``apply_multimodal_rotary_pos_emb``), 5.27 merges them in ``rotary_emb``; either
        way the step gets the merged tables."""
        cos, sin = self.rotary(h, positions)
        if cos.dim() == 3:
            return cos, sin
        sections = list(self.mrope_section) * 2
        return tuple(
            torch.cat([part[i % 3] for i, part in enumerate(table.split(sections, dim=-1))], dim=-1)
            for table in (cos, sin)
        )

    @torch.no_grad()
    def step(self, state: DecodeState, ids: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, V]`` after feeding one token per row (``ids [B, 1]``) at ``positions``
        (``[3, B, 1]`` for mrope, else ``[B, 1]``); advances ``state`` by one column."""
        h = F.embedding(ids[:, 0], self.embed)  # [B, hidden]
        rows, heads, kv, dim = h.shape[0], self.heads, self.kv_heads, self.head_dim
        cos, sin = self._rotary(h, positions)  # [B, 1, D]
        half = dim // 2
        for index, layer in enumerate(self.layers):
            qkv = F.linear(self._rms(h, layer.norm1), layer.qkv, layer.qkv_bias)
            qk = qkv[:, : (heads + kv) * dim].view(rows, heads + kv, dim)
            rotated = torch.cat([-qk[..., half:], qk[..., :half]], dim=-1)
            qk = qk * cos + rotated * sin  # rotary on q and k at once
            v = qkv[:, (heads + kv) * dim :].view(rows, kv, dim)
            attended = state.attend_rows(index, qk[:, :heads], qk[:, heads:], v, self.scaling)
            h = torch.addmm(h, attended, layer.out.t())
            gate, up = F.linear(self._rms(h, layer.norm2), layer.gate_up).chunk(2, dim=-1)
            h = torch.addmm(h, F.silu(gate) * up, layer.down.t())
        state.filled += 1
        return F.linear(self._rms(h, self.norm), self.lm_head)
