"""Dense BEV counterpart of FSD: a CenterPoint-style detector (Yin et al., CVPR 2021) on the same voxels.

FSD's headline claim (paper Sec. 1 and 4.4, Fig. 5, Table 4) is a comparison against this family: the same
dynamic voxelization and voxel feature encoder as FSD, then the voxel features are scattered onto a dense
bird's-eye-view canvas covering the WHOLE perception range (``cfg.voxel.pc_range``), a 2-D convolutional
backbone (SECOND-style blocks with BN + ReLU, a few strides, upsampled and concatenated at the output stride),
and a centre head: per-class heatmaps trained with the penalty-reduced focal loss on Gaussian targets, and a
box regression (offset, z, log size, sin / cos yaw) read at the peaks. Decoding: 3x3 max-pool peak picking,
top-k, score threshold and the same per-class rotated BEV NMS as FSD. Its cost is quadratic in the range
because every BEV cell is computed whether or not a point falls into it.

The canvas is built channels-last (``[B, C, H, W]`` with NHWC strides), which the CPU convolutions prefer
(reference/cpu_ops.md Sec. 4b: 1.35x). Rows of the canvas index y, columns index x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsd.config import FSDConfig
from fsd.model.box_head import decode_box, encode_box
from fsd.model.fsd import StageTimer
from fsd.model.losses import zero_loss
from fsd.model.types import BoxPredictions, FSDOutput, PointBatch, Targets
from fsd.model.voxel_encoder import DynamicVoxelEncoder
from fsd.ops.boxes import batched_nms_bev
from fsd.ops.runs import rank_within
from fsd.ops.segment import segment_max, unique_ids
from fsd.ops.voxelize import voxel_centers, voxelize

REG_NAMES = ("dx", "dy", "z", "log_l", "log_w", "log_h", "sin", "cos")  # encode_box with base (cx, cy, 0)


@dataclass(frozen=True)
class DenseConfig:
    """The dense BEV detector's own settings; voxelization and the VFE come from the FSDConfig.

    Backbone: block i runs at cumulative stride prod(layer_strides[:i+1]) with layer_channels[i] and
    layer_nums[i] 3x3 convs (the first one strided); each block's output is resampled to `out_stride` with
    `up_channels` channels and the results are concatenated (SECOND / CenterPoint neck).
    """

    bev_cell: tuple[float, float] | None = None  # BEV cell (x, y), m; None = the FSD voxel size (comparable)
    layer_strides: tuple[int, ...] = (1, 2, 2)  # per block, relative to the previous block
    layer_channels: tuple[int, ...] = (32, 64, 128)
    layer_nums: tuple[int, ...] = (2, 3, 3)  # 3x3 convs per block
    up_channels: int = 64  # per block, after resampling to out_stride
    out_stride: int = 2  # head resolution = bev_cell * out_stride (0.8 m at 0.4 m pillars, CenterPoint-like)
    head_channels: int = 64  # shared 3x3 conv, then one 3x3 conv + 1x1 output per branch
    # Gaussian heatmap targets (CenterNet / CenterPoint): radius from the box's l, w in output cells such that
    # a box displaced by the radius keeps IoU >= min_overlap, at least min_radius cells.
    min_overlap: float = 0.1
    min_radius: int = 2
    focal_alpha: float = 2.0  # penalty-reduced focal loss exponents (CenterNet): (1 - p)^alpha at peaks,
    focal_beta: float = 4.0  # (1 - target)^beta * p^alpha elsewhere
    heatmap_weight: float = 1.0
    reg_weight: float = 0.25  # CenterPoint's loc weight
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)  # per REG_NAMES entry
    top_k: int = 500  # peaks per sample before the score threshold and NMS (CenterPoint: 500)
    peak_kernel: int = 3  # max-pool window of peak picking

    @property
    def total_stride(self) -> int:
        return math.prod(self.layer_strides)


#: Dense counterpart of FSD's `cpu` preset: 0.4 m cells (FSD's cpu voxel), widths sized so that a 200 m
#: grid (1000 x 1000 cells) forwards in a few seconds on 2 CPU cores.
DENSE_PRESETS: dict[str, DenseConfig] = {
    "cpu": DenseConfig(),
    "tiny": DenseConfig(layer_channels=(16, 32, 32), layer_nums=(1, 1, 1), up_channels=16, head_channels=16),
}


def with_range(cfg: FSDConfig, range_m: float) -> FSDConfig:
    """The same config with the perception range set to |x|, |y| < range_m (the dense grid's extent)."""
    pc = cfg.voxel.pc_range
    return replace(
        cfg, voxel=replace(cfg.voxel, pc_range=(-range_m, -range_m, pc[2], range_m, range_m, pc[5]))
    )


def conv_bn_relu(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """Conv2d (no bias) -> BatchNorm2d -> ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class DenseBackbone(nn.Module):
    """SECOND-style 2-D backbone + neck: [B, C_in, H, W] -> [B, n_blocks * up_channels, H/s, W/s]."""

    def __init__(self, in_channels: int, dcfg: DenseConfig) -> None:
        super().__init__()
        if not (len(dcfg.layer_strides) == len(dcfg.layer_channels) == len(dcfg.layer_nums)):
            raise ValueError("layer_strides, layer_channels and layer_nums must have the same length")
        self.blocks = nn.ModuleList()
        self.ups = nn.ModuleList()
        width, stride = in_channels, 1
        for s, c, n in zip(dcfg.layer_strides, dcfg.layer_channels, dcfg.layer_nums, strict=True):
            layers = [conv_bn_relu(width, c, stride=s)] + [conv_bn_relu(c, c) for _ in range(n - 1)]
            self.blocks.append(nn.Sequential(*layers))
            width, stride = c, stride * s
            self.ups.append(_resample(c, dcfg.up_channels, stride, dcfg.out_stride))
        self.out_channels = dcfg.up_channels * len(self.blocks)

    def forward(self, canvas: Tensor) -> Tensor:
        outs = []
        x = canvas
        for block, up in zip(self.blocks, self.ups, strict=True):
            x = block(x)  # [B, C_i, H_i, W_i]
            outs.append(up(x))  # [B, U, H/s, W/s]
        return torch.cat(outs, dim=1)  # [B, n * U, H/s, W/s]


def _resample(cin: int, cout: int, stride: int, out_stride: int) -> nn.Module:
    """Map a feature map at `stride` to `out_stride`: strided conv, 1x1 conv or transposed conv."""
    if stride < out_stride:
        k = out_stride // stride
        return nn.Sequential(
            nn.Conv2d(cin, cout, k, stride=k, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
        )
    if stride == out_stride:
        return conv_bn_relu(cin, cout, kernel=1)
    k = stride // out_stride
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, k, stride=k, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class CenterHead(nn.Module):
    """Centre heatmap [B, K, H, W] logits and box regression [B, 8, H, W] (offset, z, log size, sin, cos)."""

    def __init__(self, in_channels: int, hidden: int, num_classes: int) -> None:
        super().__init__()
        self.shared = conv_bn_relu(in_channels, hidden)
        self.heatmap = nn.Sequential(conv_bn_relu(hidden, hidden), nn.Conv2d(hidden, num_classes, 1))
        self.reg = nn.Sequential(conv_bn_relu(hidden, hidden), nn.Conv2d(hidden, len(REG_NAMES), 1))
        heatmap_bias = cast(nn.Conv2d, self.heatmap[-1]).bias
        assert heatmap_bias is not None
        nn.init.constant_(heatmap_bias, -2.19)  # CenterPoint's prior, sigmoid ~ 0.1

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.shared(x)  # [B, H', h, w]
        return self.heatmap(h), self.reg(h)  # [B, K, h, w], [B, 8, h, w]


def gaussian_radius(length_cells: Tensor, width_cells: Tensor, min_overlap: float) -> Tensor:
    """Heatmap radius [M] (cells, float) of boxes with BEV extent l x w cells [M] (CenterNet's rule).

    The largest r such that a box whose corners are displaced by r keeps IoU >= min_overlap with the ground
    truth in all three cases: shifted by r along both axes (IoU = (l-r)(w-r) / (2lw - (l-r)(w-r))), shrunk
    by r on every side (IoU = (l-2r)(w-2r) / lw) and grown by r on every side (IoU = lw / (l+2r)(w+2r)).
    Each case is the smallest positive root of a quadratic; the radius is the minimum of the three.
    """
    h, w, o = length_cells, width_cells, min_overlap
    s, p = h + w, h * w
    r_shift = (s - torch.sqrt((s**2 - 4 * p * (1 - o) / (1 + o)).clamp_min(0))) / 2
    r_shrink = (2 * s - torch.sqrt((4 * s**2 - 16 * (1 - o) * p).clamp_min(0))) / 8
    r_grow = (-2 * o * s + torch.sqrt((4 * o**2 * s**2 + 16 * o * (1 - o) * p).clamp_min(0))) / (8 * o)
    return torch.minimum(torch.minimum(r_shift, r_shrink), r_grow)


def draw_heatmaps(
    centers_ij: Tensor, labels: Tensor, box_batch: Tensor, radius: Tensor, shape: tuple[int, int, int, int]
) -> Tensor:
    """Gaussian centre heatmaps [B, K, H, W] float32: each box's peak (1 at its centre cell) with
    sigma = (2 r + 1) / 6, combined with max; centers_ij [M, 2] int64 (row = y, col = x), radius [M] int64.
    """
    b, k, hgt, wid = shape
    heat = torch.zeros(b * k * hgt * wid, device=centers_ij.device)
    if len(centers_ij) == 0:
        return heat.view(shape)
    rmax = int(radius.max())
    d = torch.arange(-rmax, rmax + 1, device=centers_ij.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)  # [W2]
    sigma = (2 * radius.float() + 1) / 6  # [M]
    val = torch.exp(-(dx[None] ** 2 + dy[None] ** 2) / (2 * sigma[:, None] ** 2))  # [M, W2]
    row = centers_ij[:, :1] + dy[None]  # [M, W2]
    col = centers_ij[:, 1:] + dx[None]  # [M, W2]
    ok = (dx[None].abs() <= radius[:, None]) & (dy[None].abs() <= radius[:, None])
    ok &= (row >= 0) & (row < hgt) & (col >= 0) & (col < wid)
    plane = (box_batch * k + labels)[:, None].expand_as(row)  # [M, W2]
    flat = (plane * hgt + row) * wid + col  # [M, W2]
    heat.scatter_reduce_(0, flat[ok], val[ok], reduce="amax", include_self=True)
    return heat.view(shape)


def gaussian_focal_loss(logits: Tensor, target: Tensor, alpha: float, beta: float) -> tuple[Tensor, Tensor]:
    """Penalty-reduced pixel-wise focal loss (CenterNet Eq. 1), summed; returns (loss, number of peaks).

    logits, target: [B, K, H, W]; peaks are cells with target == 1.
    """
    pos = target.eq(1).to(logits.dtype)
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p = log_p.exp()
    pos_loss = -((1 - p) ** alpha) * log_p * pos
    neg_loss = -((1 - target) ** beta) * p**alpha * log_1mp * (1 - pos)
    return (pos_loss + neg_loss).sum(), pos.sum()


class DenseDetector(nn.Module):
    """CenterPoint-style dense BEV detector. `forward(batch, targets=None) -> FSDOutput` like FSD.

    `.cfg` is the FSDConfig (voxelization, VFE widths, classes, test settings, pc_range = the dense grid's
    extent) and `.dense_cfg` the DenseConfig.
    """

    def __init__(self, cfg: FSDConfig, dense: DenseConfig = DenseConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.dense_cfg = dense
        self.vfe = DynamicVoxelEncoder(cfg.in_channels, cfg.voxel.vfe_channels, norm=cfg.voxel.norm)
        self.backbone = DenseBackbone(self.vfe.out_channels, dense)
        self.head = CenterHead(self.backbone.out_channels, dense.head_channels, cfg.num_classes)

    # ------------------------------------------------------------------------------------------------
    @property
    def bev_cell(self) -> tuple[float, float]:
        """Input BEV cell (x, y) in metres."""
        d = self.dense_cfg.bev_cell
        return d if d is not None else (self.cfg.voxel.voxel_size[0], self.cfg.voxel.voxel_size[1])

    def grid_shape(self) -> tuple[int, int]:
        """Canvas (H = rows along y, W = columns along x), padded up to a multiple of the total stride."""
        pc = self.cfg.voxel.pc_range
        cx, cy = self.bev_cell
        wid = math.ceil(round((pc[3] - pc[0]) / cx, 6))
        hgt = math.ceil(round((pc[4] - pc[1]) / cy, 6))
        m = math.lcm(self.dense_cfg.total_stride, self.dense_cfg.out_stride)
        return -(-hgt // m) * m, -(-wid // m) * m

    def _voxel_size(self) -> tuple[float, float, float]:
        cx, cy = self.bev_cell
        return (cx, cy, self.cfg.voxel.voxel_size[2])

    # ------------------------------------------------------------------------------------------------
    def forward(self, batch: PointBatch, targets: Targets | None = None) -> FSDOutput:
        cfg = self.cfg
        device = batch.points.device
        timer = StageTimer(batch.profile, device)
        vsize, pc = self._voxel_size(), cfg.voxel.pc_range
        vox = voxelize(batch.points[:, :3], batch.batch_idx, vsize, pc)
        keep = vox.in_range_mask
        points = batch.points[keep]  # [N, F]
        p2v = vox.point_to_voxel[keep]  # [N]
        centers = voxel_centers(vox.voxel_coords, vsize, pc)  # [V, 3]
        timer.mark("voxelize")
        voxel_feats = self.vfe(points, p2v, centers, vox.num_voxels)  # [V, C]
        canvas = self._scatter(voxel_feats, vox.voxel_coords, batch.batch_size)  # [B, C, H, W]
        timer.mark("vfe_scatter")
        feats = self.backbone(canvas)  # [B, C', h, w]
        heat_logits, reg = self.head(feats)  # [B, K, h, w], [B, 8, h, w]
        timer.mark("backbone")
        stats = {
            "points": float(len(points)),
            "voxels": float(vox.num_voxels),
            "dropped": float(vox.num_dropped),
            "bev_cells": float(canvas.shape[2] * canvas.shape[3]),
        }
        losses = self._losses(heat_logits, reg, targets) if targets is not None else None
        dets = self._decode(heat_logits.detach(), reg.detach())
        timer.mark("decode_nms")
        stats.update(timer.times)
        return FSDOutput(dets.boxes, dets.scores, dets.labels, dets.batch, losses, stats)

    def _scatter(self, voxel_feats: Tensor, voxel_coords: Tensor, batch_size: int) -> Tensor:
        """Voxel features [V, C] -> dense BEV canvas [B, C, H, W] (channels-last); voxels stacked in z are
        max-pooled into their pillar; empty cells are 0."""
        hgt, wid = self.grid_shape()
        c = voxel_feats.shape[1]
        key = (voxel_coords[:, 0] * hgt + voxel_coords[:, 2]) * wid + voxel_coords[:, 1]  # [V] (b, iy, ix)
        pillar, num_pillars, cells = unique_ids(key)
        pillar_feats = segment_max(voxel_feats, pillar, num_pillars)  # [P, C]
        flat = voxel_feats.new_zeros(batch_size * hgt * wid, c)  # [B*H*W, C]
        flat = flat.index_copy(0, cells, pillar_feats)
        return flat.view(batch_size, hgt, wid, c).permute(0, 3, 1, 2)  # [B, C, H, W], NHWC strides

    # ------------------------------------------------------------------------------------------------
    def _out_geometry(self, heat_shape: torch.Size) -> tuple[float, float, float, float]:
        """(x0, y0, cell_x, cell_y) of the head's output grid: cell (i, j) is centred at
        (x0 + (j + 0.5) cell_x, y0 + (i + 0.5) cell_y)."""
        pc = self.cfg.voxel.pc_range
        cx, cy = self.bev_cell
        s = self.dense_cfg.out_stride
        return pc[0], pc[1], cx * s, cy * s

    def _losses(self, heat_logits: Tensor, reg: Tensor, targets: Targets) -> dict[str, Tensor]:
        dcfg = self.dense_cfg
        b, k, hgt, wid = heat_logits.shape
        x0, y0, cx, cy = self._out_geometry(heat_logits.shape)
        boxes = targets.boxes
        col = torch.floor((boxes[:, 0] - x0) / cx).long()  # [M]
        row = torch.floor((boxes[:, 1] - y0) / cy).long()  # [M]
        inside = (col >= 0) & (col < wid) & (row >= 0) & (row < hgt) & (targets.labels >= 0)
        col, row, boxes = col[inside], row[inside], boxes[inside]
        labels, box_batch = targets.labels[inside], targets.box_batch[inside]
        # radius from the box's axis-aligned extent in output cells (CenterPoint uses l / cell, w / cell)
        radius = gaussian_radius(boxes[:, 3] / cx, boxes[:, 4] / cy, dcfg.min_overlap)
        radius = radius.floor().long().clamp_min(dcfg.min_radius)  # [M]
        ij = torch.stack([row, col], dim=1)  # [M, 2]
        heat_t = draw_heatmaps(ij, labels, box_batch, radius, (b, k, hgt, wid))  # [B, K, h, w]
        hm, _ = gaussian_focal_loss(heat_logits.float(), heat_t, dcfg.focal_alpha, dcfg.focal_beta)
        num = max(1.0, float(len(boxes)))
        if len(boxes):
            base = torch.stack(
                [
                    x0 + (col.to(boxes.dtype) + 0.5) * cx,
                    y0 + (row.to(boxes.dtype) + 0.5) * cy,
                    torch.zeros_like(boxes[:, 0]),
                ],
                dim=1,
            )  # [M, 3] cell centres at z = 0
            target = encode_box(boxes, base)  # [M, 8]
            pred = reg.permute(0, 2, 3, 1)[box_batch, row, col].float()  # [M, 8]
            w = torch.tensor(dcfg.code_weights, device=reg.device)
            reg_loss = ((pred - target).abs() * w).sum() / num
        else:
            reg_loss = zero_loss(reg)
        return {"loss_heatmap": dcfg.heatmap_weight * hm / num, "loss_reg": dcfg.reg_weight * reg_loss}

    def _decode(self, heat_logits: Tensor, reg: Tensor) -> BoxPredictions:
        """Peaks (3x3 max-pool) -> top-k per sample -> score threshold -> per-class BEV NMS -> max_det."""
        dcfg, t = self.dense_cfg, self.cfg.test
        b, k, hgt, wid = heat_logits.shape
        x0, y0, cx, cy = self._out_geometry(heat_logits.shape)
        heat = heat_logits.float().sigmoid()  # [B, K, h, w]
        pooled = F.max_pool2d(heat, dcfg.peak_kernel, stride=1, padding=dcfg.peak_kernel // 2)
        heat = torch.where(heat == pooled, heat, torch.zeros_like(heat)).reshape(b, -1)  # [B, K*h*w]
        top = min(dcfg.top_k, heat.shape[1])
        scores, flat = torch.topk(heat, top, dim=1)  # [B, T]
        labels = flat // (hgt * wid)
        cell = flat % (hgt * wid)
        row, col = cell // wid, cell % wid  # [B, T]
        sample = torch.arange(b, device=heat.device)[:, None].expand_as(row)  # [B, T]
        scores, labels, row, col, sample = (x.reshape(-1) for x in (scores, labels, row, col, sample))
        keep = scores > t.score_thresh
        scores, labels, row, col, sample = scores[keep], labels[keep], row[keep], col[keep], sample[keep]
        r = reg.float().permute(0, 2, 3, 1)[sample, row, col]  # [D, 8]
        base = torch.stack(
            [x0 + (col.float() + 0.5) * cx, y0 + (row.float() + 0.5) * cy, torch.zeros_like(scores)], dim=1
        )  # [D, 3]
        boxes = decode_box(r, base)  # [D, 7]
        kept = batched_nms_bev(boxes, scores, sample * self.cfg.num_classes + labels, t.nms_iou)
        kept = kept[rank_within(sample[kept], scores[kept]) < t.max_det]
        order = torch.argsort(sample[kept] * 4 - scores[kept].clamp(0, 1), stable=True)
        kept = kept[order]
        return BoxPredictions(boxes[kept], scores[kept], labels[kept], sample[kept])
