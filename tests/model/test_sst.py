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


@pytest.mark.parametrize("grouping", ["bucket", "flat", "flat-block"])
def test_window_attention_matches_per_group_oracle(grouping):
    """Values and input gradients equal the oracle's (the groups' outputs are scattered in place), in
    training and at inference, however the groups are cut into chunks."""
    torch.manual_seed(0)
    cfg = EncoderConfig(
        d_model=16,
        num_heads=2,
        num_blocks=1,
        ffn_dim=32,
        window=(4, 4),
        grouping="flat" if grouping == "flat-block" else grouping,
        buckets=(4, 8, 16),
        flat_group=8,
        flat_block=2 if grouping == "flat-block" else 0,
    )
    enc = SparseWindowEncoder(16, cfg).eval()
    cells = torch.randperm(2 * 20 * 20)[:300]  # distinct (batch, ix, iy) cells
    coords = torch.stack([cells // 400, (cells % 400) // 20, cells % 20, torch.zeros_like(cells)], dim=1)
    x = torch.randn(300, 16, requires_grad=True)
    for shifted in (False, True):
        groups, pos = enc.make_groups(coords, shifted, y_major=False)
        layer = enc.layers[int(shifted)]
        got = layer.attend(x, pos, groups)
        want = _oracle_attend(layer, x, pos, groups)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
        (gx,) = torch.autograd.grad(got.sum(), [x])
        (wx,) = torch.autograd.grad(want.sum(), [x])
        torch.testing.assert_close(gx, wx, atol=1e-4, rtol=1e-4)
        # inference (the in-place softmax), with one group per chunk and with every group in one chunk
        for chunk in (1, 1 << 30):
            layer.chunk_elements = chunk
            with torch.no_grad():
                torch.testing.assert_close(layer.attend(x, pos, groups), want, atol=1e-5, rtol=1e-4)


def _groups_as_sets(coords: torch.Tensor, block: int) -> set[frozenset[tuple[int, ...]]]:
    from fsd.ops.window import flat_groups, window_partition

    part = window_partition(coords, (4, 4), shifted=False)
    groups = flat_groups(part, coords[:, 0], 8, y_major=False, block=block)
    out = set()
    for row, valid in zip(groups.index, groups.valid_mask, strict=True):
        out.add(frozenset(tuple(coords[i].tolist()) for i in row[valid]))
    return out


def test_flat_groups_cut_per_block_are_local():
    """block k: every group lies in one block of k x k windows and one sample, and a voxel added in one
    block leaves the groups of every other block as they were; block 0 (per-sample cuts) moves them all."""
    torch.manual_seed(5)
    xy = torch.unique(torch.randint(0, 64, (900, 2)), dim=0)
    coords = torch.cat([torch.zeros(len(xy), 1).long(), xy, torch.zeros(len(xy), 1).long()], 1)
    coords = torch.cat([coords, coords + torch.tensor([1, 0, 0, 0])])  # two samples
    block = 2  # windows of 4 voxels: blocks of 8 x 8 voxels
    groups = _groups_as_sets(coords, block)
    for g in groups:
        assert len({(c[0], c[1] // 8, c[2] // 8) for c in g}) == 1  # one sample, one block
    assert sum(len(g) for g in groups) == len(coords)
    # add one voxel in sample 0's first block: only that block's groups may change
    free = [(x, y) for x in range(8) for y in range(8) if not ((xy[:, 0] == x) & (xy[:, 1] == y)).any()]
    extra = torch.tensor([[0, free[0][0], free[0][1], 0]])
    moved = _groups_as_sets(torch.cat([extra, coords]), block)

    def outside(gs):
        return {g for g in gs if not any(c[0] == 0 and c[1] < 8 and c[2] < 8 for c in g)}

    assert outside(moved) == outside(groups)
    assert _groups_as_sets(torch.cat([extra, coords]), 0) != _groups_as_sets(coords, 0)
    before, after = _groups_as_sets(coords, 0), _groups_as_sets(torch.cat([extra, coords]), 0)
    assert len(outside(before) ^ outside(after)) > 10  # per-sample cuts: the change spreads far


def test_split_by_length_drops_padding_and_changes_no_output():
    from fsd.ops.window import flat_groups, split_by_length, window_partition

    torch.manual_seed(7)
    xy = torch.unique(torch.randint(0, 96, (700, 2)), dim=0)  # sparse: most windows hold a few voxels
    coords = torch.cat([torch.zeros(len(xy), 1).long(), xy, torch.zeros(len(xy), 1).long()], 1)
    part = window_partition(coords, (12, 12), False)
    flat = flat_groups(part, coords[:, 0], 64, False, 1)
    split = split_by_length(flat, (8, 16, 32))
    widths = [g.index.shape[1] for g in split]
    assert widths == sorted(widths) and set(widths) <= {8, 16, 32, 64}
    real = torch.cat([g.index[g.valid_mask] for g in split])
    assert torch.equal(torch.sort(real).values, torch.arange(len(coords)))  # every token once
    assert sum(g.index.numel() for g in split) < flat.index.numel() / 2  # most of the padding is gone
    layer = WindowAttentionLayer(32, 4, 64, 0.0).eval()
    x, pos = torch.randn(len(coords), 32), torch.randn(len(coords), 32)
    with torch.no_grad():
        torch.testing.assert_close(
            layer.attend(x, pos, split), layer.attend(x, pos, [flat]), atol=1e-5, rtol=1e-5
        )
