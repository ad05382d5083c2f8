"""The window-attention layer against a slow oracle: plain softmax attention over each group's real tokens."""

from __future__ import annotations

import math

import pytest
import torch

from fsd.config import EncoderConfig
from fsd.model.sst import SparseWindowEncoder, WindowAttentionLayer


def _oracle_attend(layer: WindowAttentionLayer, x, pos, groups):
    c = x.shape[1]
    h = layer.num_heads
    out = torch.zeros_like(x)
    for group in groups:
        for row, valid in zip(group.index, group.valid_mask, strict=True):
            idx = row[valid]
            q, k = torch.nn.functional.linear(x[idx] + pos[idx], layer.qk.weight, layer.qk.bias).chunk(
                2, dim=1
            )
            v = torch.nn.functional.linear(x[idx], layer.v.weight, layer.v.bias)
            q, k, v = (t.view(len(idx), h, c // h).transpose(0, 1) for t in (q, k, v))  # [H, L, C/H]
            att = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c // h), dim=-1)
            out[idx] = (att @ v).transpose(0, 1).reshape(len(idx), c)
    return out


@pytest.mark.parametrize("grouping", ["bucket", "flat"])
def test_window_attention_matches_per_group_oracle(grouping):
    torch.manual_seed(0)
    cfg = EncoderConfig(
        d_model=16,
        num_heads=2,
        num_blocks=1,
        ffn_dim=32,
        window=(4, 4),
        grouping=grouping,
        buckets=(4, 8, 16),
        flat_group=8,
    )
    enc = SparseWindowEncoder(16, cfg).eval()
    cells = torch.randperm(2 * 20 * 20)[:300]  # distinct (batch, ix, iy) cells
    coords = torch.stack([cells // 400, (cells % 400) // 20, cells % 20, torch.zeros_like(cells)], dim=1)
    x = torch.randn(300, 16)
    for shifted in (False, True):
        groups, pos = enc.make_groups(coords, shifted, y_major=False)
        layer = enc.layers[int(shifted)]
        got = layer.attend(x, pos, groups)
        torch.testing.assert_close(got, _oracle_attend(layer, x, pos, groups), atol=1e-5, rtol=1e-4)
