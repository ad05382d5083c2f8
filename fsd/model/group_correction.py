"""Group correction + SIR2 (FSD Sec. 3.4).

The points inside each slightly enlarged proposal form its corrected group, regardless of earlier group
ids, background points included. SIR2 (6 layers) sees each point's features plus its offsets to the
proposal's boundaries, and predicts per proposal a residual to the ground truth and an IoU score.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from fsd.config import CorrectionConfig
from fsd.model.layers import mlp
from fsd.model.sir import SIR, Gate, Part
from fsd.ops.boxes import points_in_boxes_pairs
from fsd.ops.segment import segment_count, segment_max

GEOMETRY_CHANNELS = 13


def _rotate_z(xy: Tensor, angle: Tensor) -> Tensor:
    """Rotate xy [P, 2] by angle [P] radians counter-clockwise."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], dim=1)


def proposal_geometry(xyz: Tensor, boxes: Tensor, enlarge: float) -> Tensor:
    """Per point-in-proposal geometry [P, 13] for points xyz [P, 3] and their proposals boxes [P, 7].

    Local xyz in the box frame (3), distances to the 6 faces (6), margin flag (inside the enlarged box
    but outside the box) (1), xyz - box centre in the world frame (3).
    """
    d = xyz - boxes[:, :3]  # [P, 3]
    local = torch.cat([_rotate_z(d[:, :2], -boxes[:, 6]), d[:, 2:3]], dim=1)  # [P, 3]
    half = boxes[:, 3:6] / 2  # [P, 3]
    faces = torch.cat([half - local, half + local], dim=1)  # [P, 6]
    margin = (faces.min(dim=1).values < 0).to(xyz.dtype)[:, None]  # [P, 1]
    return torch.cat([local, faces, margin, d], dim=1)  # [P, 13]


def fold_yaw(angle: Tensor) -> Tensor:
    """Map a yaw difference to [-pi/2, pi/2): the residual heading is direction-agnostic."""
    return torch.remainder(angle + torch.pi / 2, torch.pi) - torch.pi / 2


def encode_residual(gt: Tensor, rois: Tensor) -> Tensor:
    """Residual target [R, 7] of ground truth gt [R, 7] in the frame of proposals rois [R, 7]."""
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)[:, None]  # [R, 1]
    dxy = _rotate_z(gt[:, :2] - rois[:, :2], -rois[:, 6]) / diag  # [R, 2]
    dz = ((gt[:, 2] - rois[:, 2]) / rois[:, 5])[:, None]
    dsize = torch.log(gt[:, 3:6].clamp_min(1e-3) / rois[:, 3:6])  # [R, 3]
    dyaw = fold_yaw(gt[:, 6] - rois[:, 6])[:, None]
    return torch.cat([dxy, dz, dsize, dyaw], dim=1)


def decode_residual(res: Tensor, rois: Tensor) -> Tensor:
    """Refined boxes [R, 7] from residuals res [R, 7] and proposals rois [R, 7]."""
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)[:, None]
    xy = rois[:, :2] + _rotate_z(res[:, :2] * diag, rois[:, 6])
    z = rois[:, 2:3] + res[:, 2:3] * rois[:, 5:6]
    size = rois[:, 3:6] * torch.exp(res[:, 3:6].clamp(max=3.0))
    yaw = rois[:, 6:7] + res[:, 6:7]
    if res.shape[1] >= 8:  # the "reversed" logit of the full heading
        yaw = torch.where(res[:, 7:8] > 0, yaw + torch.pi, yaw)
    yaw = torch.remainder(yaw + torch.pi, 2 * torch.pi) - torch.pi
    return torch.cat([xy, z, size, yaw], dim=1)


def reversed_target(gt_yaw: Tensor, roi_yaw: Tensor) -> Tensor:
    """1.0 where the ground truth [R] points opposite to its proposal [R] (more than 90 degrees off), else 0."""
    return (torch.cos(gt_yaw - roi_yaw) < 0).to(gt_yaw.dtype)


class GroupCorrection(nn.Module):
    """Gather points in enlarged proposals, run SIR2, predict residual [R, 7] (+ a reversed logit: [R, 8] when
    cfg.direction) and IoU logit [R]."""

    def __init__(self, point_channels: int, feat_channels: int, cfg: CorrectionConfig, gate: Gate) -> None:
        super().__init__()
        self.cfg = cfg
        self.sir = SIR(
            point_channels + GEOMETRY_CHANNELS,
            feat_channels,
            GEOMETRY_CHANNELS,
            cfg.width,
            cfg.num_layers,
            gate,
        )
        self.shared = mlp(self.sir.out_channels, (cfg.head_hidden, cfg.head_hidden))
        self.iou = nn.Linear(cfg.head_hidden, 1)
        self.res = nn.Linear(cfg.head_hidden, 7)
        nn.init.zeros_(self.res.weight)
        nn.init.zeros_(self.res.bias)
        if cfg.direction:
            self.flip = ReversedHead(cfg.head_hidden)

    def forward(
        self,
        xyz: Tensor,
        point_raw: Tensor,
        point_feats: Callable[[Tensor], Tensor | list[Part]],
        batch_idx: Tensor,
        rois: Tensor,
        roi_batch: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Returns residual [R, 7 or 8], IoU logits [R] and the non-empty mask [R] bool.

        point_feats(idx) gives the features [Q, C] of the points idx [Q] (gathered on demand), or their parts.
        """
        enlarged = torch.cat([rois[:, :3], rois[:, 3:6] + self.cfg.enlarge, rois[:, 6:]], dim=1)  # [R, 7]
        pidx, ridx = points_in_boxes_pairs(
            xyz, batch_idx, enlarged.detach(), roi_batch, self.cfg.max_points_per_box
        )  # [Q], [Q]
        num_rois = len(rois)
        geom = (
            proposal_geometry(xyz[pidx], rois[ridx].detach(), self.cfg.enlarge) * self.cfg.geometry_scale
        )  # [Q, 13]
        raw = torch.cat([point_raw[pidx], geom], dim=1)  # [Q, R0 + 13]
        _, group_feats = self.sir(raw, point_feats(pidx), geom, ridx, num_rois)  # [R, L*2W]
        h = self.shared(group_feats)  # [R, H]
        nonempty = torch.bincount(ridx, minlength=num_rois) > 0  # [R]
        res = self.res(h)  # [R, 7]
        if self.cfg.direction:
            local = geom[:, :3] / self.cfg.geometry_scale  # [Q, 3] metres in the proposal's frame
            profile = height_profile(local, rois[ridx].detach(), ridx, num_rois, self.flip.bins)  # [R, 2B]
            res = torch.cat([res, self.flip(profile, h.detach())[:, None]], dim=1)  # [R, 8]
        return res, self.iou(h).squeeze(1), nonempty


def height_profile(local: Tensor, boxes: Tensor, ids: Tensor, num_rois: int, bins: int) -> Tensor:
    """Front-to-back shape of each proposal [R, 2 * bins]: per length bin, the highest point (as a fraction of
    the height, -1 when empty) and log(1 + points).

    local: [Q, 3] point coordinates in their proposal's frame (x along the heading), boxes [Q, 7] the points'
    proposals, ids [Q] the proposal index. A car's cabin stands behind a long hood: the profile shows which end
    is the front.
    """
    u = local[:, 0] / boxes[:, 3] + 0.5  # [Q] 0 at the back face, 1 at the front
    b = (u * bins).floor().long().clamp_(0, bins - 1)  # [Q]
    zn = local[:, 2] / boxes[:, 5]  # [Q]
    key = ids * bins + b  # [Q]
    top = segment_max(zn[:, None], key, num_rois * bins)[:, 0]  # [R*B]
    n = segment_count(key, num_rois * bins)  # [R*B]
    top = torch.where(n > 0, top, torch.full_like(top, -1.0))
    count = torch.log1p(n.to(local.dtype))  # [R*B]
    return torch.cat([top.view(num_rois, bins), count.view(num_rois, bins)], dim=1)  # [R, 2B]


class ReversedHead(nn.Module):
    """The stage-2 "reversed" logit of the full heading: MLP over the height profile and SIR2's pooled features
    (detached, so the direction never bends the residual and IoU features)."""

    def __init__(self, feat_channels: int, bins: int = 10, hidden: int = 64) -> None:
        super().__init__()
        self.bins = bins
        self.mlp = mlp(2 * bins + feat_channels, (hidden, hidden))
        self.out = nn.Linear(hidden, 1)

    def forward(self, profile: Tensor, feats: Tensor) -> Tensor:
        return self.out(self.mlp(torch.cat([profile, feats], dim=1))).squeeze(1)  # [R]
