"""Teacher worker: a frozen copy of the round-start policy under the privileged context.

For each routed response it runs one forward over (teacher context, student response) and
returns only the top-k ids + log-probs at the response's answer tokens (Eq. 5-6). The full
vocabulary distribution exists for one micro-batch at a time and never leaves this worker.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from fire_plugin.psd import teacher_topk

from ..models.model import load_model_and_processor
from ..sampling.sequences import Sampling, generate, grouped_response_logits
from .dist import resolve_device
from .roles import TeacherRole


class TeacherWorker:
    def __init__(self, role: TeacherRole, model_path: str, threads: int = 1):
        self.device = resolve_device(role.device)
        torch.set_num_threads(max(1, threads))
        dtype = torch.bfloat16 if self.device == "cuda" else torch.float32
        self.model, self.processor = load_model_and_processor(
            model_path,
            dtype=dtype,
            device=self.device,
            max_pixels=role.model.max_pixels,
            min_pixels=role.model.min_pixels,
        )
        self.model.eval().requires_grad_(False)
        self.top_k = role.top_k
        self.model_path = model_path

    def _answer_rows(self, messages, responses, answer_masks, micro_batch_size: int, privileged: bool):
        """Per response, its temperature-1 logits at its answer-mask positions ``[n_i, V]``; a
        group's responses share one prompt forward (shared_prompt). ``privileged``: the prompts are
        c^T; otherwise they are student contexts c^S and pass the leak guard."""
        for lo in range(0, len(responses), micro_batch_size):
            hi = lo + micro_batch_size
            logits, _, _ = grouped_response_logits(
                self.model, self.processor, messages[lo:hi], responses[lo:hi], privileged=privileged
            )  # [b, R, V]
            for row, mask in enumerate(answer_masks[lo:hi]):
                mask = torch.as_tensor(mask, dtype=torch.bool)
                yield logits[row, : len(mask)][mask.to(logits.device)].float()
            del logits

    @torch.no_grad()
    def topk(
        self,
        teacher_messages: Sequence[Sequence[dict]],
        responses: Sequence[Sequence[int]],
        answer_masks: Sequence[torch.Tensor],
        micro_batch_size: int,
        privileged: bool = True,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per response: ``(ids [n_i, k], logprobs [n_i, k])`` at its answer-mask positions."""
        out = []
        for rows in self._answer_rows(teacher_messages, responses, answer_masks, micro_batch_size, privileged):
            ids, logp = teacher_topk(rows, self.top_k)
            out.append((ids.cpu(), logp.cpu()))
        return out

    @torch.no_grad()
    def answer_nll(
        self,
        messages: Sequence[Sequence[dict]],
        targets: Sequence[Sequence[int]],
        answer_masks: Sequence[torch.Tensor],
        micro_batch_size: int,
        privileged: bool,
    ) -> list[float]:
        """Per target: the mean negative log-likelihood (nats/token) of its answer tokens, teacher-forced
        after ``messages`` (c^T with ``privileged``, else c^S): how well these weights know the answer."""
        out = []
        rows_of = self._answer_rows(messages, targets, answer_masks, micro_batch_size, privileged)
        for rows, target, mask in zip(rows_of, targets, answer_masks):
            ids = torch.as_tensor(list(target), dtype=torch.long)[torch.as_tensor(mask, dtype=torch.bool)]
            out.append(float(torch.nn.functional.cross_entropy(rows, ids.to(rows.device))))
        return out

    def generate(self, teacher_messages: Sequence[Sequence[dict]], sampling: Sampling, privileged: bool = True) -> list:
        """The teacher's own answers to its contexts (the mechanism probe, ``trainer.teacher_probe_prompts``):
        what it knows where PSD applies it. ``privileged``: c^T; else c^S under the leak guard."""
        return generate(self.model, self.processor, teacher_messages, sampling, privileged=privileged)

    def topk_timed(self, *args) -> tuple[list, float]:
        start = time.perf_counter()
        out = self.topk(*args)
        return out, time.perf_counter() - start

    def weights_path(self) -> str:
        return self.model_path
