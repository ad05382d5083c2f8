"""Sparse voxel encoder: SST-style single-stride sparse regional attention (FSD Sec. 3.1, SST).

Attention runs only over non-empty voxels, inside BEV windows that alternate between regular and
shifted placement. Tokens are grouped per window into padded token-count buckets with key-padding
masks (`grouping="bucket"`, as SST), or into equal-size flat groups (`grouping="flat"`, faster on CPU).
A 2-D sine/cosine encoding of the in-window position is added to queries and keys. No dense BEV tensor.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsd.config import EncoderConfig
from fsd.ops.window import (
    TokenGroups,
    WindowPartition,
    bucket_groups,
    flat_groups,
    split_by_length,
    window_partition,
)


def sine_position_encoding(in_window_xy: Tensor, window: tuple[int, int], channels: int) -> Tensor:
    """2-D sine/cosine encoding of in-window offsets from the window centre: [V, 2] int64 -> [V, C]."""
    half = channels // 2
    quarter = half // 2
    centre = torch.tensor([(window[0] - 1) / 2, (window[1] - 1) / 2], device=in_window_xy.device)
    rel = in_window_xy.float() - centre  # [V, 2]
    freq = 1000.0 ** (-torch.arange(quarter, device=rel.device, dtype=torch.float32) / max(quarter, 1))
    parts = []
    for axis in range(2):
        ang = rel[:, axis : axis + 1] * freq  # [V, C/4]
        parts += [torch.sin(ang), torch.cos(ang)]
    pe = torch.cat(parts, dim=1)  # [V, 4 * C/4]
    if pe.shape[1] < channels:
        pe = F.pad(pe, (0, channels - pe.shape[1]))  # [V, C]
    return pe


class WindowAttentionLayer(nn.Module):
    """One post-norm transformer layer over token groups: LN(x + MHA(x)), LN(x + FFN(x))."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qk = nn.Linear(d_model, 2 * d_model)
        self.v = nn.Linear(d_model, d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, d_model))
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = dropout
        self.out_channels = d_model

    # score elements per attention chunk: [chunk * H, L, L] fp32 scores of about 1 MiB stay in cache between
    # the product, the softmax and the product with v
    chunk_elements = 1 << 18

    def attend(self, x: Tensor, pos: Tensor, groups: list[TokenGroups]) -> Tensor:
        """Attention of tokens x [V, C] within each group; returns [V, C].

        q, k and v are projected on the V real rows (padding rows are never projected), then gathered per
        length class into [G * H, L, C/H]. Scores are batched matrix products, with padding keys at -inf
        added by the product itself, over chunks of groups whose scores fit in cache. For groups of 8-64 tokens
        this is faster on CPU at 2 threads than the fused attention kernel, whose blocking is built for long
        sequences; it is the same softmax (padding keys get weight 0 either way).
        """
        num_tokens, channels = x.shape
        heads = self.num_heads
        head_dim = channels // heads
        # [q, k] = (x + pos) W_qk^T + b_qk, v = x W_v^T + b_v, on the real rows only
        qk = torch.addmm(self.qk.bias, x + pos, self.qk.weight.T)  # [V, 2C]
        v = torch.addmm(self.v.bias, x, self.v.weight.T)  # [V, C]
        out = v.new_zeros(num_tokens + 1, channels)  # padded queries land in row V
        scale = head_dim**-0.5
        in_place = not torch.is_grad_enabled()
        for group in groups:
            num_groups, length = group.index.shape
            # additive key mask: 0 for real tokens, -inf for padding (every group holds a real token)
            key_bias = torch.zeros(num_groups, 1, 1, length, dtype=v.dtype, device=v.device)
            key_bias.masked_fill_(~group.valid_mask[:, None, None, :], float("-inf"))
            step = max(1, self.chunk_elements // (heads * length * length))
            for s in range(0, num_groups, step):
                e = min(num_groups, s + step)
                n = e - s
                index = group.index[s:e].flatten()  # [n * L], padding = V
                # padding keys are masked, so they may read any real row: clamp V to V - 1
                src = index.clamp_max(num_tokens - 1)
                gqk = (
                    qk.index_select(0, src)
                    .view(n, length, 2, heads, head_dim)
                    .permute(2, 0, 3, 1, 4)
                    .reshape(2, n * heads, length, head_dim)
                )  # [2, n * H, L, C/H]
                gv = (
                    v.index_select(0, src)
                    .view(n, length, heads, head_dim)
                    .transpose(1, 2)
                    .reshape(-1, length, head_dim)
                )  # [n * H, L, C/H]
                bias = key_bias[s:e].expand(n, heads, 1, length).reshape(n * heads, 1, length)
                scores = torch.baddbmm(bias, gqk[0], gqk[1].transpose(1, 2), alpha=scale)  # [n * H, L, L]
                probs = torch.softmax(scores, dim=-1, out=scores) if in_place else scores.softmax(dim=-1)
                o = torch.bmm(probs, gv)  # [n * H, L, C/H]
                out.index_copy_(
                    0, index, o.view(n, heads, length, head_dim).transpose(1, 2).reshape(-1, channels)
                )
        return out[:num_tokens]  # [V, C]

    def forward(self, x: Tensor, pos: Tensor, groups: list[TokenGroups]) -> Tensor:
        attn = self.proj(self.attend(x, pos, groups))  # [V, C]
        x = self.norm1(x + F.dropout(attn, self.dropout, self.training))
        x = self.norm2(x + F.dropout(self.ffn(x), self.dropout, self.training))
        return x  # [V, C]


class SparseWindowEncoder(nn.Module):
    """Stack of (regular, shifted) window-attention layer pairs over non-empty voxels."""

    def __init__(self, in_channels: int, cfg: EncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.input_proj = nn.Linear(in_channels, cfg.d_model) if in_channels != cfg.d_model else nn.Identity()
        self.layers = nn.ModuleList(
            WindowAttentionLayer(cfg.d_model, cfg.num_heads, cfg.ffn_dim, cfg.dropout)
            for _ in range(2 * cfg.num_blocks)
        )
        self.out_channels = cfg.d_model

    def partition(self, voxel_coords: Tensor, shifted: bool) -> tuple[WindowPartition, Tensor]:
        """The window partition of the voxels and its in-window position encoding [V, C]."""
        part = window_partition(voxel_coords, self.cfg.window, shifted)
        return part, sine_position_encoding(part.in_window_xy, self.cfg.window, self.cfg.d_model)

    def make_groups(
        self,
        voxel_coords: Tensor,
        shifted: bool,
        y_major: bool,
        partition: tuple[WindowPartition, Tensor] | None = None,
    ) -> tuple[list[TokenGroups], Tensor]:
        """Attention groups and position encoding of one layer placement; `partition` reuses
        self.partition(voxel_coords, shifted) when the caller has it (the y-major layers share it)."""
        part, pos = partition if partition is not None else self.partition(voxel_coords, shifted)
        if self.cfg.grouping == "bucket":
            return bucket_groups(part, self.cfg.buckets), pos
        groups = flat_groups(part, voxel_coords[:, 0], self.cfg.flat_group, y_major, self.cfg.flat_block)
        return split_by_length(groups, (8, 16, 24, 32, 48)), pos

    def forward(self, voxel_feats: Tensor, voxel_coords: Tensor) -> Tensor:
        """voxel_feats [V, C_in], voxel_coords [V, 4] (batch, ix, iy, iz) -> [V, d_model]."""
        x = self.input_proj(voxel_feats)  # [V, C]
        if len(x) == 0:
            return x
        plans: dict[tuple[bool, bool], tuple[list[TokenGroups], Tensor]] = {}
        partitions: dict[bool, tuple[WindowPartition, Tensor]] = {}
        for i, layer in enumerate(self.layers):
            shifted = i % 2 == 1
            y_major = (i // 2) % 2 == 1
            plan_key = (shifted, y_major if self.cfg.grouping == "flat" else False)
            if plan_key not in plans:
                if shifted not in partitions:
                    partitions[shifted] = self.partition(voxel_coords, shifted)
                plans[plan_key] = self.make_groups(voxel_coords, *plan_key, partitions[shifted])
            groups, pos = plans[plan_key]
            x = layer(x, pos, groups)  # [V, C]
        return x
