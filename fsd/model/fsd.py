"""The FSD detector (Fan et al., NeurIPS 2022, Fig. 3): one forward from points to boxes.

voxelize -> voxel feature encoder -> sparse window-attention encoder -> point features
-> segmentation + voting -> class-aware grouping (CCL) -> SIR -> box per group
-> group correction + SIR2 -> NMS. Variants (paper Table 5) are one config field:
`plain` (a box from every voxel), `agg` (grouping + pooled group features, no SIR), `nogc` (no group
correction), `full`.
"""

from __future__ import annotations

import functools
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import replace

import torch
from torch import Tensor, nn

from fsd.config import FSDConfig
from fsd.model.box_head import BoxHead, decode_box
from fsd.model.group_correction import GroupCorrection, decode_residual
from fsd.model.grouping import group_points
from fsd.model.layers import LinNormAct
from fsd.model.losses import (
    box_losses,
    correction_losses,
    segmentation_losses,
    shift_consistency_loss,
    zero_loss,
)
from fsd.model.seg_vote_head import SegVoteHead, decode_vote
from fsd.model.sir import SIR, Part
from fsd.model.sst import SparseWindowEncoder
from fsd.model.targets import first_containing_box
from fsd.model.types import BoxPredictions, FSDOutput, Groups, PointBatch, PointStage, StageOutputs, Targets
from fsd.model.voxel_encoder import DynamicVoxelEncoder
from fsd.ops.boxes import batched_nms_bev
from fsd.ops.hardware import cpu_bf16_native
from fsd.ops.runs import rank_within
from fsd.ops.segment import broadcast, segment_max, segment_mean
from fsd.ops.voxelize import voxel_centers, voxelize


class StageTimer:
    """Wall time per stage in ms when profiling (synchronises CUDA so times are real)."""

    def __init__(self, enabled: bool, device: torch.device) -> None:
        self.enabled = enabled
        self.cuda = device.type == "cuda"
        self.times: dict[str, float] = {}
        self.last = time.perf_counter()

    def mark(self, name: str) -> None:
        if not self.enabled:
            return
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.times[f"ms_{name}"] = self.times.get(f"ms_{name}", 0.0) + (now - self.last) * 1000
        self.last = now


def native_bf16(device: torch.device) -> bool:
    """Whether the device runs bf16 matmuls natively (elsewhere they are emulated and slower than fp32)."""
    return _native_bf16(device.type, device.index)


def resolved_precision(precision: str, device: torch.device) -> str:
    """What InferenceConfig.precision runs as on this device: "bf16" or "fp32" ("auto": bf16 where native)."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


@functools.cache
def _native_bf16(kind: str, index: int | None) -> bool:
    device = torch.device(kind) if index is None else torch.device(kind, index)
    if device.type == "cuda":
        with torch.cuda.device(device):
            return torch.cuda.is_bf16_supported()
    if device.type == "cpu":  # never an emulated path (fsd.ops.hardware.cpu_bf16_native)
        return cpu_bf16_native()
    return False


class FSD(nn.Module):
    """Fully Sparse 3D Object Detector. `forward(batch, targets=None) -> FSDOutput`."""

    def __init__(self, cfg: FSDConfig) -> None:
        super().__init__()
        self.cfg = cfg
        k = cfg.num_classes
        self.vfe = DynamicVoxelEncoder(cfg.in_channels, cfg.voxel.vfe_channels, norm=cfg.voxel.norm)
        self.encoder = SparseWindowEncoder(self.vfe.out_channels, cfg.encoder)
        point_ch = self.encoder.out_channels + 3  # voxel feature ++ offset to voxel centre
        raw_ch = cfg.in_channels  # xyz (normalised) + extra channels
        direction = cfg.sir.direction
        if cfg.variant == "plain":
            self.voxel_head = BoxHead(self.encoder.out_channels, cfg.sir.head_hidden, k, direction)
            return
        self.seg_head = SegVoteHead(
            point_ch, cfg.head.hidden, k, norm=cfg.head.norm, seg_loss=cfg.head.seg_loss
        )
        seg_ch = self.seg_head.seg_channels
        stage1_feat_ch = point_ch + seg_ch + 3  # point features, segmentation logits, the group's class vote
        if cfg.variant == "agg":
            self.agg = LinNormAct(raw_ch + stage1_feat_ch + 3, cfg.sir.width)
            group_ch = 2 * self.agg.out_channels  # max ++ mean pooling
        else:
            self.sir = SIR(raw_ch, stage1_feat_ch, 3, cfg.sir.width, cfg.sir.num_layers, cfg.sir.gate)
            group_ch = self.sir.out_channels
        self.box_head = BoxHead(group_ch, cfg.sir.head_hidden, k, direction)
        if cfg.variant == "full":
            self.correction = GroupCorrection(raw_ch, point_ch + seg_ch, cfg.correction, cfg.sir.gate)

    # ------------------------------------------------------------------------------------------------
    def forward(self, batch: PointBatch, targets: Targets | None = None) -> FSDOutput:
        """Final detections of the batch; losses iff targets are given."""
        out = self.forward_stages(batch, targets)
        d = out.detections
        return FSDOutput(d.boxes.detach(), d.scores.detach(), d.labels, d.batch, out.losses, out.stats)

    def forward_stages(self, batch: PointBatch, targets: Targets | None = None) -> StageOutputs:
        """The whole pipeline, returning every stage's output (Fig. 3): each stage assembles its own input
        and returns (its result, its losses); this method only wires them, and _finish ends every variant
        alike."""
        cfg = self.cfg
        timer = StageTimer(batch.profile, batch.points.device)
        pts, stats = self._encode(batch, timer)
        if cfg.variant == "plain":
            stage1, plain_losses = self._plain(pts, targets)
            timer.mark("heads")
            return self._finish(timer, stats, targets, stage1, (plain_losses,))

        pts, seg_losses = self._segment(pts, targets)
        timer.mark("heads")
        step = targets.step if (targets is not None and self.training) else None
        xyz = pts.points[:, :3]
        groups = group_points(
            xyz, pts.batch_idx, pts.class_scores, pts.votes, cfg.grouping, step, pts.point_to_voxel
        )
        stats.update(fg_points=float(len(groups.point_idx)), groups=float(groups.num_groups))
        timer.mark("grouping")
        stage1, group_losses = self._recognise(pts, groups, targets)
        timer.mark("sir")
        if cfg.variant in ("agg", "nogc"):
            return self._finish(
                timer, stats, targets, stage1, (seg_losses, group_losses), points=pts, groups=groups
            )

        rois = self._select_proposals(stage1, targets)
        stats["proposals"] = float(len(rois.boxes))
        refined, rank_scores, corr_losses = self._correct(pts, rois, targets)
        timer.mark("correction")
        return self._finish(
            timer,
            stats,
            targets,
            stage1,
            (seg_losses, group_losses, corr_losses),
            points=pts,
            groups=groups,
            rois=rois,
            refined=refined,
            rank_scores=rank_scores,
        )

    def _finish(
        self,
        timer: StageTimer,
        stats: dict[str, float],
        targets: Targets | None,
        stage1: BoxPredictions,
        stage_losses: tuple[dict[str, Tensor], ...],
        *,
        points: PointStage | None = None,
        groups: Groups | None = None,
        rois: BoxPredictions | None = None,
        refined: BoxPredictions | None = None,
        rank_scores: Tensor | None = None,
    ) -> StageOutputs:
        """The tail every variant shares: the final NMS over the last stage's boxes (refined, else stage1;
        ranked by rank_scores, else their scores), the stage times into stats, the stages' losses in stage
        order as one dict (None without targets), and the bundle of every stage's output."""
        dets = self._final_nms(stage1 if refined is None else refined, rank_scores=rank_scores)
        timer.mark("nms")
        stats.update(timer.times)
        losses = None if targets is None else {k: v for part in stage_losses for k, v in part.items()}
        return StageOutputs(points, groups, stage1, rois, refined, dets, losses, stats)

    # ------------------------------------------------------------------------------------------------
    def _encode(self, batch: PointBatch, timer: StageTimer) -> tuple[PointStage, dict[str, float]]:
        """Dynamic voxelization, voxel feature encoder, sparse window attention (Sec. 3.1).

        Returns a PointStage whose head outputs are still empty (filled by _segment).
        """
        cfg = self.cfg
        raw = batch.points
        if cfg.voxel.z_clamp:  # onto [z_min, z_max): no point enters or leaves the range through its z bounds
            z_lo, z_hi = cfg.voxel.pc_range[2], cfg.voxel.pc_range[5]
            raw = raw.clone()
            raw[:, 2].clamp_(z_lo, z_hi - 1e-3)
        vox = voxelize(raw[:, :3], batch.batch_idx, cfg.voxel.voxel_size, cfg.voxel.pc_range)
        keep = vox.in_range_mask
        points = raw[keep]  # [N, F]
        batch_idx = batch.batch_idx[keep]  # [N]
        p2v = vox.point_to_voxel[keep]  # [N]
        centers = voxel_centers(vox.voxel_coords, cfg.voxel.voxel_size, cfg.voxel.pc_range)  # [V, 3]
        timer.mark("voxelize")
        voxel_feats = self.vfe(points, p2v, centers, vox.num_voxels)  # [V, C]
        with self._feature_amp(voxel_feats):
            voxel_feats = self.encoder(voxel_feats, vox.voxel_coords).float()  # [V, C]
        timer.mark("encoder")
        stats = {
            "points": float(len(points)),
            "voxels": float(vox.num_voxels),
            "dropped": float(vox.num_dropped),
        }
        offset = points[:, :3] - broadcast(centers, p2v)  # [N, 3]
        empty = points.new_zeros(0)
        pts = PointStage(points, batch_idx, p2v, voxel_feats, offset, empty, empty, empty, empty)
        return pts, stats

    def _feature_amp(self, like: Tensor) -> AbstractContextManager:
        """bf16 autocast for the feature-only stages (window attention, segmentation head) at inference when
        cfg.test.precision is "bf16": their inputs are learned features and sub-voxel offsets, never raw
        coordinates (in bf16 a coordinate of 50 m is only good to 0.25 m), and they carry most of the matmuls.
        Training is left to the trainer's own AMP setting."""
        on = resolved_precision(self.cfg.test.precision, like.device) == "bf16"
        if not on or self.training or torch.is_grad_enabled():
            # a context, not autocast(enabled=False): that would switch off a trainer's own AMP inside it
            return nullcontext()
        return torch.autocast(like.device.type, dtype=torch.bfloat16)

    def _point_feat_parts(self, pts: PointStage, idx: Tensor) -> list[Part]:
        """Point features [P, C+3] of points idx [P] (voxel feature ++ offset to the voxel centre) as parts for
        LinNormAct.forward_parts: never materialised; the voxel part is multiplied per voxel, then gathered."""
        return [(pts.voxel_feats, pts.point_to_voxel[idx]), (pts.voxel_offset[idx], None)]

    def _segment(self, pts: PointStage, targets: Targets | None) -> tuple[PointStage, dict[str, Tensor]]:
        """Per-point segmentation and centre voting (Sec. 3.2), with L_sem and L_vote."""
        with self._feature_amp(pts.voxel_feats):
            seg_logits, vote_codes = self.seg_head.forward_parts(
                [(pts.voxel_feats, pts.point_to_voxel), (pts.voxel_offset, None)]
            )  # [N, S], [N, K, 3]
        seg_logits, vote_codes = seg_logits.float(), vote_codes.float()
        votes = decode_vote(vote_codes)  # [N, K, 3]
        class_scores = self.seg_head.class_scores(seg_logits.detach())  # [N, K]
        pts = replace(
            pts, seg_logits=seg_logits, vote_codes=vote_codes, votes=votes, class_scores=class_scores
        )
        if targets is None:
            return pts, {}
        xyz = pts.points[:, :3]
        point_box = first_containing_box(xyz, pts.batch_idx, targets)  # [N]
        losses = segmentation_losses(self.cfg, seg_logits, vote_codes, xyz, point_box, targets)
        if targets.pairs and self.cfg.loss.consistency > 0:
            losses["loss_consist"] = self.cfg.loss.consistency * shift_consistency_loss(
                seg_logits, vote_codes, pts.batch_idx, self.seg_head.softmax
            )
        return pts, losses

    def _recognise(
        self, pts: PointStage, groups: Groups, targets: Targets | None
    ) -> tuple[BoxPredictions, dict[str, Tensor]]:
        """Sparse Instance Recognition (Sec. 3.3) and one box per group, with L_cls, L_reg (and L_dir)."""
        cfg = self.cfg
        xyz = pts.points[:, :3]
        gidx, p2g, g = groups.point_idx, groups.point_to_group, groups.num_groups
        raw = self._raw_channels(pts)  # [N, R0]
        class_vote = pts.vote_codes[gidx, groups.group_class[p2g]].detach()  # [P, 3]
        feats = self._point_feat_parts(pts, gidx) + [
            (pts.seg_logits[gidx].detach(), None),
            (class_vote, None),
        ]
        rel = xyz[gidx] - broadcast(groups.group_center, p2g)  # [P, 3]  X - p_avg(X', I)[I]
        if cfg.variant == "agg":
            h = self.agg.forward_parts([(raw[gidx], None), *feats, (rel, None)])  # [P, W]
            group_feats = torch.cat([segment_max(h, p2g, g), segment_mean(h, p2g, g)], dim=1)  # [G, 2W]
        else:
            # feats [P, C'] = point features ++ seg logits ++ class vote, passed as parts (never concatenated)
            _, group_feats = self.sir(raw[gidx], feats, rel, p2g, g)  # [G, L*2W]
        cls_logits, reg = (t.float() for t in self.box_head(group_feats))  # [G, K], [G, 8 or 10]; fp32 boxes
        boxes1 = decode_box(reg, groups.group_center)  # [G, 7]
        scores1, labels1 = cls_logits.sigmoid().max(dim=1)  # [G]
        stage1 = BoxPredictions(boxes1, scores1, labels1, groups.group_batch)
        if targets is None:
            return stage1, {}
        if g == 0:
            z = zero_loss(cls_logits, reg, group_feats)
            return stage1, {"loss_cls": z, "loss_reg": z, **({"loss_dir": z} if reg.shape[1] >= 10 else {})}
        # a group is positive if its centre lies inside a ground-truth box
        box = first_containing_box(groups.group_center, groups.group_batch, targets)  # [G]
        return stage1, box_losses(cfg, cls_logits, reg, groups.group_center, box, targets)

    def _correct(
        self, pts: PointStage, rois: BoxPredictions, targets: Targets | None
    ) -> tuple[BoxPredictions, Tensor, dict[str, Tensor]]:
        """Group correction + SIR2 (Sec. 3.4): refined boxes with final scores, their NMS rank scores (the
        stage-1 scores), and L_res, L_iou."""
        cfg = self.cfg
        seg_detached = pts.seg_logits.detach()

        def corr_feats(idx: Tensor) -> list[Part]:
            return self._point_feat_parts(pts, idx) + [(seg_detached[idx], None)]  # parts of [Q, C+3+S]

        res, iou_logits, nonempty = self.correction(
            pts.points[:, :3], self._raw_channels(pts), corr_feats, pts.batch_idx, rois.boxes, rois.batch
        )
        res, iou_logits = res.float(), iou_logits.float()  # fp32 boxes and scores under bf16 autocast
        losses = {}
        if targets is not None:
            losses = correction_losses(cfg, res, iou_logits, nonempty, rois, targets)
        if cfg.test.flip_bias and res.shape[1] >= 8:
            bias = torch.tensor(cfg.test.flip_bias, dtype=res.dtype, device=res.device)[rois.labels]  # [R]
            res = torch.cat([res[:, :7], (res[:, 7] - bias)[:, None]], dim=1)
        refined = decode_residual(res, rois.boxes)  # [R, 7]
        iou_scores = iou_logits.sigmoid()
        if cfg.test.final_score == "iou":
            final_scores = iou_scores
        else:
            final_scores = torch.sqrt(iou_scores * rois.scores)
        keep = nonempty & (rois.scores > cfg.test.score_thresh)
        final = BoxPredictions(refined, final_scores, rois.labels, rois.batch)[keep]
        return final, rois.scores[keep], losses

    def _raw_channels(self, pts: PointStage) -> Tensor:
        """Raw point channels [N, R0]: xyz / xyz_norm, then the extra channels (intensity, ...)."""
        norm = torch.tensor(self.cfg.sir.xyz_norm, device=pts.points.device)
        return torch.cat([pts.points[:, :3] / norm, pts.points[:, 3:]], dim=1)

    # ------------------------------------------------------------------------------------------------
    def _plain(self, pts: PointStage, targets: Targets | None) -> tuple[BoxPredictions, dict[str, Tensor]]:
        """FSD_plain: one box per voxel, regressed from the voxel's point mean."""
        v = len(pts.voxel_feats)
        base = segment_mean(pts.points[:, :3], pts.point_to_voxel, v)  # [V, 3]
        voxel_batch = torch.zeros(v, dtype=torch.long, device=base.device)
        voxel_batch[pts.point_to_voxel] = pts.batch_idx  # [V]  every voxel holds at least one point
        cls_logits, reg = (t.float() for t in self.voxel_head(pts.voxel_feats))  # [V, K], [V, 8 or 10]
        boxes = decode_box(reg, base)
        scores, labels = cls_logits.sigmoid().max(dim=1)
        losses = {}
        if targets is not None:
            box = first_containing_box(base, voxel_batch, targets)  # [V]
            losses = box_losses(self.cfg, cls_logits, reg, base, box, targets)
        keep = scores > self.cfg.test.score_thresh
        keep &= rank_within(voxel_batch, torch.where(keep, scores, -1.0)) < 4 * self.cfg.test.max_det
        return BoxPredictions(boxes, scores, labels, voxel_batch)[keep].detach(), losses

    def _select_proposals(self, stage1: BoxPredictions, targets: Targets | None) -> BoxPredictions:
        """Proposals for group correction.

        Test: stage-1 boxes above the score threshold, NMS, at most max_proposals per sample. Training: the
        top train_proposals stage-1 boxes (train_mode "topk") or the test path capped at train_proposals
        ("nms": stage 2 learns on the proposals it will see), plus jittered copies of every ground truth.
        """
        cc = self.cfg.correction
        stage1 = stage1.detach()
        if targets is not None and self.training:
            if cc.train_mode == "nms":
                pred = self._nms_proposals(stage1, cc.train_proposals)
            else:
                pred = stage1[rank_within(stage1.batch, stage1.scores) < cc.train_proposals]
            gt = targets.boxes.repeat(cc.gt_jitter_copies, 1)  # [M*c, 7]
            dev = gt.device
            noise = torch.randn(len(gt), 7, device=dev)
            if cc.jitter_scaled:
                centre = noise[:, :3] * gt[:, 3:6] * torch.tensor([0.1, 0.1, 0.05], device=dev)
            else:
                centre = noise[:, :3] * 0.2 * torch.tensor([1.0, 1.0, 0.5], device=dev)
            size = gt[:, 3:6] * torch.exp(noise[:, 3:6] * 0.05)
            yaw = gt[:, 6:] + noise[:, 6:] * 0.1
            if cc.direction:  # half the ground-truth proposals point backwards: the reversed logit sees both
                yaw = yaw + torch.pi * (torch.rand(len(gt), 1, device=dev) < 0.5)
            jittered = BoxPredictions(
                torch.cat([gt[:, :3] + centre, size, yaw], 1),
                torch.ones(len(gt), device=dev),
                targets.labels.repeat(cc.gt_jitter_copies),
                targets.box_batch.repeat(cc.gt_jitter_copies),
            )
            return BoxPredictions.cat([pred, jittered])
        return self._nms_proposals(stage1, cc.max_proposals)

    def _nms_proposals(self, stage1: BoxPredictions, cap: int) -> BoxPredictions:
        """Stage-1 boxes above the score threshold, per-sample per-class NMS, at most cap per sample."""
        cand = stage1[stage1.scores > self.cfg.test.score_thresh]
        kept = batched_nms_bev(
            cand.boxes, cand.scores, cand.batch * self.cfg.num_classes + cand.labels, self.cfg.test.nms_iou
        )
        kept = kept[rank_within(cand.batch[kept], cand.scores[kept]) < cap]
        return cand[kept]

    def _final_nms(self, preds: BoxPredictions, rank_scores: Tensor | None = None) -> BoxPredictions:
        """Per-sample, per-class rotated BEV NMS, then at most max_det boxes per sample.

        rank_scores [R] (default: the scores) order the NMS; boxes within ego_radius of the sensor are dropped.
        """
        t = self.cfg.test
        keep = preds.scores > (t.score_thresh if rank_scores is None else -1.0)
        if t.ego_radius > 0:
            # no object can sit on the sensor: boxes there are the vehicle's own returns
            keep &= preds.boxes[:, 0] ** 2 + preds.boxes[:, 1] ** 2 >= t.ego_radius**2
        cand = preds[keep]
        rank = cand.scores if rank_scores is None else rank_scores[keep]
        kept = batched_nms_bev(
            cand.boxes.detach(), rank.detach(), cand.batch * self.cfg.num_classes + cand.labels, t.nms_iou
        )
        kept = kept[rank_within(cand.batch[kept], cand.scores[kept]) < t.max_det]
        order = torch.argsort(cand.batch[kept] * 4 - cand.scores[kept].detach().clamp(0, 1), stable=True)
        return cand[kept[order]]
