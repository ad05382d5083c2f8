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
        k = self.num_classes
        seg: Tensor | None = None
        vote: Tensor | None = None
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            h = first.finish(rows(s, e), folded)
            for layer in self.mlp[1:]:
                h = layer(h)
            if seg is None or vote is None:  # the compute dtype (under autocast) is known after one chunk
                seg, vote = h.new_empty(n, self.seg_channels), h.new_empty(n, 3 * k)
                w_seg, b_seg = self.seg.weight.to(h.dtype).T, self.seg.bias.to(h.dtype)
                w_vote, b_vote = self.vote.weight.to(h.dtype).T, self.vote.bias.to(h.dtype)
            torch.addmm(b_seg, h, w_seg, out=seg[s:e])
            torch.addmm(b_vote, h, w_vote, out=vote[s:e])
        assert seg is not None and vote is not None  # n > chunk here
        return seg, vote.view(-1, k, 3)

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
