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
from fsd.ops.window import TokenGroups, bucket_groups, flat_groups, split_by_length, window_partition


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

    def attend(self, x: Tensor, pos: Tensor, groups: list[TokenGroups]) -> Tensor:
        """Attention of tokens x [V, C] within each group; returns [V, C]."""
        num_tokens, channels = x.shape
        heads = self.num_heads
        out: Tensor | None = None  # [V + 1, C] in the attention's dtype; padded queries land in row V
        for group in groups:
            num_groups, length = group.index.shape
            index = group.index.flatten()  # [G * L], padding = V
            # padding keys are masked, so they may read any real row: clamp V to V - 1 instead of padding x
            src = index.clamp_max(num_tokens - 1)
            xg = x.index_select(
                0, src
            )  # [G * L, C]: gather the C-channel tokens, then project in group order
            # [q, k] = (x + pos) W_qk^T + b_qk, v = x W_v^T + b_v
            qk = torch.addmm(self.qk.bias, xg + pos.index_select(0, src), self.qk.weight.T)  # [G * L, 2C]
            v = torch.addmm(self.v.bias, xg, self.v.weight.T)  # [G * L, C]
            qk = qk.view(num_groups, length, 2, heads, -1)
            gq, gk = qk[:, :, 0].transpose(1, 2), qk[:, :, 1].transpose(1, 2)  # [G, H, L, C/H]
            gv = v.view(num_groups, length, heads, -1).transpose(1, 2)  # [G, H, L, C/H]
            mask = group.valid_mask[:, None, None, :]  # [G, 1, 1, L]
            o = F.scaled_dot_product_attention(gq, gk, gv, attn_mask=mask)  # [G, H, L, C/H]
            o = o.transpose(1, 2).reshape(num_groups * length, channels)  # [G * L, C]
            if out is None:
                out = o.new_zeros(num_tokens + 1, channels)
            out.index_copy_(0, index, o)  # groups are disjoint; out is a fresh buffer no backward needs
        if out is None:
            return x.new_zeros(num_tokens, channels)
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

    def make_groups(
        self, voxel_coords: Tensor, shifted: bool, y_major: bool
    ) -> tuple[list[TokenGroups], Tensor]:
        part = window_partition(voxel_coords, self.cfg.window, shifted)
        pos = sine_position_encoding(part.in_window_xy, self.cfg.window, self.cfg.d_model)  # [V, C]
        if self.cfg.grouping == "bucket":
            return bucket_groups(part, self.cfg.buckets), pos
        groups = flat_groups(part, voxel_coords[:, 0], self.cfg.flat_group, y_major, self.cfg.flat_block)
        return split_by_length(groups), pos

    def forward(self, voxel_feats: Tensor, voxel_coords: Tensor) -> Tensor:
        """voxel_feats [V, C_in], voxel_coords [V, 4] (batch, ix, iy, iz) -> [V, d_model]."""
        x = self.input_proj(voxel_feats)  # [V, C]
        if len(x) == 0:
            return x
        plans = {}
        for i, layer in enumerate(self.layers):
            shifted = i % 2 == 1
            y_major = (i // 2) % 2 == 1
            plan_key = (shifted, y_major if self.cfg.grouping == "flat" else False)
            if plan_key not in plans:
                plans[plan_key] = self.make_groups(voxel_coords, *plan_key)
            groups, pos = plans[plan_key]
            x = layer(x, pos, groups)  # [V, C]
        return x
