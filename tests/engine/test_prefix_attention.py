"""Shared-prefix decode attention (engine/sampling/prefix_attention.py): one copy of each prompt's keys and
values for its G rows gives what SDPA gives over every row's own full copy, before and after
finished rows leave; and the model forward outside a decode step is SDPA's own."""

from types import SimpleNamespace

import torch
import torch.nn.functional as F

from recipe.fire_vla.engine.sampling.prefix_attention import (
    _ACTIVE,
    DecodeState,
    _written_out,
    attention,
    attention_with_lse,
)


def _reference(q, prompt_k, prompt_v, mask, own_k, own_v, index, scaling):
    """SDPA over [the row's prompt copy | its own columns], GQA by repeating key/value heads."""
    k = torch.cat([prompt_k.index_select(0, index), own_k], dim=2)
    v = torch.cat([prompt_v.index_select(0, index), own_v], dim=2)
    attend = torch.cat(
        [mask.index_select(0, index).bool(), torch.ones(len(index), own_k.shape[2], dtype=torch.bool)], 1
    )
    g = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(g, 1), v.repeat_interleave(g, 1)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attend[:, None, None, :], scale=scaling).transpose(1, 2)


def test_decode_steps_equal_sdpa_over_full_copies_before_and_after_rows_leave():
    g = torch.Generator().manual_seed(0)
    P, G, KV, H, D, Lp, layers = 3, 4, 2, 6, 8, 7, 2
    prompt_k = [torch.randn(P, KV, Lp, D, generator=g) for _ in range(layers)]
    prompt_v = [torch.randn(P, KV, Lp, D, generator=g) for _ in range(layers)]
    mask = torch.ones(P, Lp, dtype=torch.long)
    mask[1, :3] = 0  # left padding of a shorter prompt
    cache = SimpleNamespace(layers=[SimpleNamespace(keys=k, values=v) for k, v in zip(prompt_k, prompt_v)])
    index = torch.arange(P).repeat_interleave(G)
    state = DecodeState.start(cache, mask, index, max_new_tokens=5)
    assert state.rows_per_prompt == G and state.prompt_keys[0].shape[0] == P  # one copy per prompt
    own_k = [torch.zeros(P * G, KV, 0, D) for _ in range(layers)]
    own_v = [torch.zeros(P * G, KV, 0, D) for _ in range(layers)]
    rows = index.clone()
    for step in range(4):
        if step == 2:  # rows 1, 5, 6 and 11 finished and leave
            keep = torch.tensor([i for i in range(len(rows)) if i not in (1, 5, 6, 11)])
            state.keep(keep)
            rows = rows[keep]
            own_k, own_v = [k[keep] for k in own_k], [v[keep] for v in own_v]
        for layer in range(layers):
            q = torch.randn(len(rows), H, 1, D, generator=g)
            k, v = torch.randn(len(rows), KV, 1, D, generator=g), torch.randn(len(rows), KV, 1, D, generator=g)
            got = state.attend(layer, q, k, v, scaling=D**-0.5)
            own_k[layer], own_v[layer] = torch.cat([own_k[layer], k], 2), torch.cat([own_v[layer], v], 2)
            want = _reference(q, prompt_k[layer], prompt_v[layer], mask, own_k[layer], own_v[layer], rows, D**-0.5)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        state.filled += 1


def test_rows_not_in_equal_runs_get_a_prompt_copy_each():
    cache = SimpleNamespace(layers=[SimpleNamespace(keys=torch.randn(2, 1, 3, 4), values=torch.randn(2, 1, 3, 4))])
    state = DecodeState.start(cache, torch.ones(2, 3, dtype=torch.long), torch.tensor([0, 0, 1]), 4)
    assert state.rows_per_prompt == 1 and state.prompt_keys[0].shape[0] == 3
    torch.testing.assert_close(state.prompt_keys[0][1], cache.layers[0].keys[0])


def test_outside_a_decode_step_the_attention_is_sdpas():
    module = SimpleNamespace(num_key_value_groups=1, is_causal=True, training=False)
    q, k, v = torch.randn(2, 2, 5, 4), torch.randn(2, 2, 5, 4), torch.randn(2, 2, 5, 4)
    assert _ACTIVE.get() is None
    out, _ = attention(module, q, k, v, None, scaling=0.5)
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v, is_causal=True, scale=0.5).transpose(1, 2))


def test_the_cpu_kernel_and_the_written_out_path_give_one_attention_and_log_sum_exp():
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(3, 2, n, 8, generator=g) for n in (4, 9, 9))
    bias = torch.zeros(3, 1, 1, 9).masked_fill(torch.arange(9) < 2, float("-inf"))  # left padding
    for b in (None, bias):
        out, lse = attention_with_lse(q, k, v, 0.3, b)
        ref_out, ref_lse = _written_out(q, k, v, 0.3, b)
        scores = q @ k.transpose(-1, -2) * 0.3 + (0 if b is None else b)
        torch.testing.assert_close(lse, torch.logsumexp(scores, -1))
        torch.testing.assert_close(ref_lse, torch.logsumexp(scores, -1))
        torch.testing.assert_close(out, ref_out)
        torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v, attn_mask=b, scale=0.3))
