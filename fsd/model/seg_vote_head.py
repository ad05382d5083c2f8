"""Point segmentation and centre voting head (FSD Sec. 3.2).

Point features are the voxel feature of each point's voxel concatenated with the point's offset to the
voxel centre. The head predicts segmentation logits and, per class, a 3-D offset to the box's gravity
centre in sign(d)*sqrt(|d|) encoding (decoded as v*|v|). Segmentation is either K sigmoid logits (focal
loss, the official Waymo recipe) or K + 1 softmax logits, background last (the official AV2 recipe).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from fsd.model.layers import Norm, mlp, rows_of_concat


def encode_vote(offset: Tensor) -> Tensor:
    """sign(d) * sqrt(|d|) of offsets [..., 3] in metres."""
    return torch.sign(offset) * torch.sqrt(offset.abs())


def decode_vote(code: Tensor) -> Tensor:
    """Inverse of encode_vote: v * |v| (metres)."""
    return code * code.abs()


class SegVoteHead(nn.Module):
    """MLP -> seg_logits [N, S] (S = K sigmoid, or K + 1 softmax) and vote codes [N, K, 3]."""

    def __init__(
        self,
        in_channels: int,
        hidden: tuple[int, ...],
        num_classes: int,
        norm: Norm = "ln",
        seg_loss: Literal["focal", "softmax"] = "focal",
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.softmax = seg_loss == "softmax"
        self.seg_channels = num_classes + 1 if self.softmax else num_classes
        self.mlp = mlp(in_channels, hidden, norm=norm)
        self.seg = nn.Linear(self.mlp.out_channels, self.seg_channels)
        self.vote = nn.Linear(self.mlp.out_channels, 3 * num_classes)
        nn.init.normal_(self.seg.weight, std=0.01)
        prior = -math.log((1 - 0.01) / 0.01)  # foreground prior 0.01
        if self.softmax:
            nn.init.zeros_(self.seg.bias)
            with torch.no_grad():
                self.seg.bias[-1] = -prior + math.log(num_classes)  # p(background) about 0.99
        else:
            nn.init.constant_(self.seg.bias, prior)
        nn.init.normal_(self.vote.weight, std=0.01)
        nn.init.zeros_(self.vote.bias)

    def forward(self, point_feats: Tensor) -> tuple[Tensor, Tensor]:
        return self._heads(self.mlp(point_feats))

    def forward_parts(
        self, parts: list[tuple[Tensor, Tensor | None]], chunk: int = 16384
    ) -> tuple[Tensor, Tensor]:
        """The head on the concatenation of parts (x, broadcast index or None), without building it.

        Without autograd, points are processed in chunks of `chunk` rows so each chunk's activations stay in
        cache (same results, less memory traffic).
        """
        first = self.mlp[0]
        x0, ids0 = parts[0]
        n = len(ids0) if ids0 is not None else len(x0)
        if torch.is_grad_enabled() or n <= chunk:
            h = first.forward_parts(parts)  # [N, H]
            for layer in self.mlp[1:]:
                h = layer(h)
            return self._heads(h)
        weight, bias, folded = first.fused()
        rows = rows_of_concat(weight, parts, bias)
        k, s_ch = self.num_classes, self.seg_channels
        out: Tensor | None = None
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            h = first.finish(rows(s, e), folded)
            for layer in self.mlp[1:]:
                h = layer(h)
            if out is None:  # the compute dtype (under autocast) is known after one chunk
                # segmentation and votes as one product: a 6- or 15-wide output costs nearly as much as 21
                out = h.new_empty(n, s_ch + 3 * k)
                w_out = torch.cat([self.seg.weight, self.vote.weight]).to(h.dtype).T.contiguous()
                b_out = torch.cat([self.seg.bias, self.vote.bias]).to(h.dtype)
            torch.addmm(b_out, h, w_out, out=out[s:e])
        assert out is not None  # n > chunk here
        return out[:, :s_ch], out[:, s_ch:].view(-1, k, 3)  # column views of one [N, S + 3K] buffer

    def class_scores(self, seg_logits: Tensor) -> Tensor:
        """Per-class foreground probabilities [N, K] from seg_logits [N, S] (sigmoid, or softmax minus bg)."""
        if self.softmax:
            # a softmax along a 6-wide row axis is ~10x slower on CPU than along the long axis of the
            # transpose; the result is a class-major view [N, K] whose columns (read per class by the
            # grouping) are contiguous
            return seg_logits.T.contiguous().softmax(dim=0)[: self.num_classes].T  # [N, K]
        return seg_logits.sigmoid()  # [N, K]

    def _heads(self, h: Tensor) -> tuple[Tensor, Tensor]:
        seg_logits = self.seg(h)  # [N, S]
        vote_codes = self.vote(h).view(-1, self.num_classes, 3)  # [N, K, 3]
        return seg_logits, vote_codes
