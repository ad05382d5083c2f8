"""The FSD detector (Fan et al., NeurIPS 2022, Fig. 3): one forward from points to boxes.

voxelize -> voxel feature encoder -> sparse window-attention encoder -> point features
-> segmentation + voting -> class-aware grouping (CCL) -> SIR -> box per group
-> group correction + SIR2 -> NMS. Variants (paper Table 5) are one config field:
`plain` (a box from every voxel), `agg` (grouping + pooled group features, no SIR), `nogc` (no group
correction), `full`.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsd.config import FSDConfig
from fsd.losses import iou_soft_label, sigmoid_focal_loss, soft_bce_with_logits, zero_loss
from fsd.model.box_head import BoxHead, decode_box, direction_loss, encode_box
from fsd.model.group_correction import GroupCorrection, decode_residual, encode_residual
from fsd.model.grouping import group_points, rank_within
from fsd.model.layers import LinNormAct
from fsd.model.seg_vote_head import SegVoteHead, decode_vote, encode_vote
from fsd.model.sir import SIR
from fsd.model.sst import SparseWindowEncoder
from fsd.model.types import BoxPredictions, FSDOutput, PointBatch, Targets
from fsd.model.voxel_encoder import DynamicVoxelEncoder
from fsd.ops.boxes import batched_nms_bev
from fsd.ops.segment import broadcast, segment_max, segment_mean
from fsd.ops.voxelize import voxel_centers, voxelize
from fsd.targets import first_containing_box, match_proposals

REG_WEIGHTS = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.2, 0.2)  # centre, size, sin/cos yaw (official RPN)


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
            group_ch = 2 * cfg.sir.width
        else:
            self.sir = SIR(raw_ch, stage1_feat_ch, 3, cfg.sir.width, cfg.sir.num_layers, cfg.sir.gate)
            group_ch = self.sir.out_channels
        self.box_head = BoxHead(group_ch, cfg.sir.head_hidden, k, direction)
        if cfg.variant == "full":
            self.correction = GroupCorrection(raw_ch, point_ch + seg_ch, cfg.correction, cfg.sir.gate)

    # ------------------------------------------------------------------------------------------------
    def forward(self, batch: PointBatch, targets: Targets | None = None) -> FSDOutput:
        cfg = self.cfg
        device = batch.points.device
        timer = StageTimer(batch.profile, device)
        vox = voxelize(batch.points[:, :3], batch.batch_idx, cfg.voxel.voxel_size, cfg.voxel.pc_range)
        keep = vox.in_range_mask
        points = batch.points[keep]  # [N, F]
        batch_idx = batch.batch_idx[keep]  # [N]
        p2v = vox.point_to_voxel[keep]  # [N]
        xyz = points[:, :3]
        centers = voxel_centers(vox.voxel_coords, cfg.voxel.voxel_size, cfg.voxel.pc_range)  # [V, 3]
        timer.mark("voxelize")
        voxel_feats = self.vfe(points, p2v, centers, vox.num_voxels)  # [V, C]
        voxel_feats = self.encoder(voxel_feats, vox.voxel_coords)  # [V, C]
        timer.mark("encoder")
        stats = {
            "points": float(len(points)),
            "voxels": float(vox.num_voxels),
            "dropped": float(vox.num_dropped),
        }
        losses: dict[str, Tensor] | None = {} if targets is not None else None
        point_box = first_containing_box(xyz, batch_idx, targets) if targets is not None else None

        if cfg.variant == "plain":
            preds = self._plain(voxel_feats, xyz, p2v, vox, targets, point_box, losses)
            timer.mark("heads")
            dets = self._final_nms(preds)
            timer.mark("nms")
            stats.update(timer.times)
            return FSDOutput(dets.boxes, dets.scores, dets.labels, dets.batch, losses, stats)

        # point feature = voxel feature ++ offset to the voxel centre, [N, C+3]; it is never materialised for
        # all N points: the head's first layer multiplies the voxel part per voxel, later stages gather rows
        offset = xyz - broadcast(centers, p2v)  # [N, 3]

        def point_feats(idx: Tensor) -> Tensor:
            return torch.cat([voxel_feats.index_select(0, p2v[idx]), offset[idx]], dim=1)  # [P, C+3]

        seg_logits, vote_codes = self.seg_head.forward_parts(
            [(voxel_feats, p2v), (offset, None)]
        )  # [N, S], [N, K, 3]
        offsets = decode_vote(vote_codes)  # [N, K, 3]
        class_scores = self.seg_head.class_scores(seg_logits.detach())  # [N, K]
        timer.mark("heads")
        if targets is not None:
            losses.update(self._seg_losses(seg_logits, vote_codes, xyz, point_box, targets))
        step = targets.step if (targets is not None and self.training) else None
        groups = group_points(xyz, batch_idx, class_scores, offsets, cfg.grouping, step)
        stats.update(fg_points=float(len(groups.point_idx)), groups=float(groups.num_groups))
        timer.mark("grouping")

        gidx, p2g, g = groups.point_idx, groups.point_to_group, groups.num_groups
        raw = torch.cat(
            [xyz / torch.tensor(cfg.sir.xyz_norm, device=device), points[:, 3:]], dim=1
        )  # [N, R0]
        class_vote = vote_codes[gidx, groups.group_class[p2g]].detach()  # [P, 3]
        feats = torch.cat([point_feats(gidx), seg_logits[gidx].detach(), class_vote], dim=1)  # [P, C']
        rel = xyz[gidx] - broadcast(groups.group_center, p2g)  # [P, 3]  X - p_avg(X', I)[I]
        if cfg.variant == "agg":
            h = self.agg(torch.cat([raw[gidx], feats, rel], dim=1))  # [P, W]
            group_feats = torch.cat([segment_max(h, p2g, g), segment_mean(h, p2g, g)], dim=1)  # [G, 2W]
        else:
            _, group_feats = self.sir(raw[gidx], feats, rel, p2g, g)  # [G, L*2W]
        cls_logits, reg = self.box_head(group_feats)  # [G, K], [G, 8]
        boxes1 = decode_box(reg, groups.group_center)  # [G, 7]
        scores1, labels1 = cls_logits.sigmoid().max(dim=1)  # [G]
        stage1 = BoxPredictions(boxes1, scores1, labels1, groups.group_batch)
        timer.mark("sir")
        if targets is not None:
            losses.update(self._group_losses(cls_logits, reg, groups, targets, group_feats))

        if cfg.variant in ("agg", "nogc"):
            dets = self._final_nms(stage1)
            timer.mark("nms")
            stats.update(timer.times)
            return FSDOutput(dets.boxes, dets.scores, dets.labels, dets.batch, losses, stats)

        rois = self._select_proposals(stage1, targets)
        stats["proposals"] = float(len(rois.boxes))
        seg_detached = seg_logits.detach()

        def corr_feats(idx: Tensor) -> Tensor:
            return torch.cat([point_feats(idx), seg_detached[idx]], dim=1)  # [Q, C+3+K]

        res, iou_logits, nonempty = self.correction(xyz, raw, corr_feats, batch_idx, rois.boxes, rois.batch)
        refined = decode_residual(res, rois.boxes)  # [R, 7]
        timer.mark("correction")
        if targets is not None:
            losses.update(self._correction_losses(res, iou_logits, nonempty, rois, targets))
        iou_scores = iou_logits.sigmoid()
        if cfg.test.final_score == "iou":
            final_scores = iou_scores
        else:
            final_scores = torch.sqrt(iou_scores * rois.scores)
        keep = nonempty & (rois.scores > cfg.test.score_thresh)
        final = BoxPredictions(refined[keep], final_scores[keep], rois.labels[keep], rois.batch[keep])
        dets = self._final_nms(final, rank_scores=rois.scores[keep])
        timer.mark("nms")
        stats.update(timer.times)
        return FSDOutput(dets.boxes.detach(), dets.scores.detach(), dets.labels, dets.batch, losses, stats)

    # ------------------------------------------------------------------------------------------------
    def _seg_losses(
        self, seg_logits: Tensor, vote_codes: Tensor, xyz: Tensor, point_box: Tensor, targets: Targets
    ) -> dict[str, Tensor]:
        k = self.cfg.num_classes
        head = self.cfg.head
        fg = point_box >= 0  # [N]
        labels = torch.where(fg, targets.labels[point_box.clamp_min(0)], torch.full_like(point_box, k))
        num_fg = max(1.0, float(fg.sum()))
        if head.seg_loss == "softmax":
            # cross entropy over K classes + background (last), background weighted down; mean over weights
            weights = torch.ones(k + 1, device=seg_logits.device)
            weights[k] = head.bg_weight
            ce = F.cross_entropy(seg_logits, labels, reduction="none")  # [N]
            point_w = weights[labels]  # [N]
            sem = (ce * point_w).sum() / point_w.sum().clamp_min(1e-6)
        else:
            onehot = F.one_hot(labels, k + 1)[:, :k].to(seg_logits.dtype)  # [N, K]
            sem = sigmoid_focal_loss(seg_logits, onehot, head.focal_alpha, head.focal_gamma) / num_fg
        w = self.cfg.loss
        if bool(fg.any()):
            fg_idx = torch.nonzero(fg).flatten()
            box = targets.boxes[point_box[fg_idx]]  # [P, 7]
            offset = box[:, :3] - xyz[fg_idx]  # [P, 3] metres
            pred = vote_codes[fg_idx, labels[fg_idx]]  # [P, 3]  the ground-truth class's channel only
            if head.vote_loss == "metric":
                scale = (0.5 * torch.sqrt(box[:, 3] ** 2 + box[:, 4] ** 2)).clamp_min(0.5)  # [P]
                vote = ((decode_vote(pred) - offset).abs().sum(dim=1) / scale).sum() / num_fg
            else:
                vote = F.l1_loss(pred, encode_vote(offset), reduction="sum") / num_fg
        else:
            vote = zero_loss(vote_codes)
        return {"loss_sem": w.sem * sem, "loss_vote": w.vote * vote}

    def _group_losses(
        self, cls_logits: Tensor, reg: Tensor, groups, targets: Targets, group_feats: Tensor
    ) -> dict[str, Tensor]:
        """L_cls and L_reg: a group is positive if its centre lies inside a ground-truth box."""
        if groups.num_groups == 0:
            z = zero_loss(cls_logits, reg, group_feats)
            return {"loss_cls": z, "loss_reg": z, **({"loss_dir": z} if reg.shape[1] >= 10 else {})}
        box = first_containing_box(groups.group_center, groups.group_batch, targets)  # [G]
        return self._box_losses(cls_logits, reg, groups.group_center, box, targets)

    def _box_losses(
        self, cls_logits: Tensor, reg: Tensor, base: Tensor, box: Tensor, targets: Targets
    ) -> dict[str, Tensor]:
        """Focal class loss and weighted L1 regression of one box per element; box [R] is -1 or a GT index."""
        pos = box >= 0
        k = self.cfg.num_classes
        labels = torch.where(pos, targets.labels[box.clamp_min(0)], torch.full_like(box, k))
        onehot = F.one_hot(labels, k + 1)[:, :k].to(cls_logits.dtype)
        num_pos = max(1.0, float(pos.sum()))
        cls = sigmoid_focal_loss(cls_logits, onehot, 0.25, 2.0) / num_pos
        out = {"loss_cls": self.cfg.loss.cls * cls}
        if bool(pos.any()):
            gt = targets.boxes[box[pos]]  # [R+, 7]
            target = encode_box(gt, base[pos])  # [R+, 8]
            weights = torch.tensor(REG_WEIGHTS, device=reg.device)
            reg_loss = ((reg[pos, :8] - target).abs() * weights).sum() / num_pos
            if reg.shape[1] >= 10:
                out["loss_dir"] = self.cfg.loss.dir * direction_loss(reg[pos], gt[:, 6]) / num_pos
        else:
            reg_loss = zero_loss(reg)
            if reg.shape[1] >= 10:
                out["loss_dir"] = zero_loss(reg)
        out["loss_reg"] = self.cfg.loss.reg * reg_loss
        return out

    def _correction_losses(
        self, res: Tensor, iou_logits: Tensor, nonempty: Tensor, rois: BoxPredictions, targets: Targets
    ) -> dict[str, Tensor]:
        from fsd.ops.boxes import iou_3d_aligned

        w = self.cfg.loss
        best_iou, gt_idx = match_proposals(rois.boxes, rois.labels, rois.batch, targets)
        pos_thr = torch.tensor(self.cfg.correction.pos_iou, device=res.device)[rois.labels]
        pos = (best_iou >= pos_thr) & nonempty & (gt_idx >= 0)
        if bool(pos.any()):
            target = encode_residual(targets.boxes[gt_idx[pos]], rois.boxes[pos])
            res_loss = F.l1_loss(res[pos], target, reduction="sum") / max(1.0, float(pos.sum()))
        else:
            res_loss = zero_loss(res)
        if bool(nonempty.any()):
            # the IoU branch scores the refined box: q from its IoU with the matched ground truth
            refined = decode_residual(res.detach(), rois.boxes)
            has_gt = gt_idx >= 0
            iou_ref = torch.zeros_like(best_iou)
            if bool(has_gt.any()):
                iou_ref[has_gt] = iou_3d_aligned(refined[has_gt], targets.boxes[gt_idx[has_gt]])
            q = iou_soft_label(iou_ref)
            iou_loss = soft_bce_with_logits(iou_logits[nonempty], q[nonempty])
        else:
            iou_loss = zero_loss(iou_logits)
        return {"loss_res": w.res * res_loss, "loss_iou": w.iou * iou_loss}

    # ------------------------------------------------------------------------------------------------
    def _plain(self, voxel_feats, xyz, p2v, vox, targets, point_box, losses) -> BoxPredictions:
        """FSD_plain: one box per voxel, regressed from the voxel's point mean."""
        v = vox.num_voxels
        base = segment_mean(xyz, p2v, v)  # [V, 3]
        voxel_batch = vox.voxel_coords[:, 0]
        cls_logits, reg = self.voxel_head(voxel_feats)  # [V, K], [V, 8]
        boxes = decode_box(reg, base)
        scores, labels = cls_logits.sigmoid().max(dim=1)
        if targets is not None:
            box = first_containing_box(base, voxel_batch, targets)  # [V]
            losses.update(self._box_losses(cls_logits, reg, base, box, targets))
        keep = scores > self.cfg.test.score_thresh
        keep &= rank_within(voxel_batch, torch.where(keep, scores, -1.0)) < 4 * self.cfg.test.max_det
        return BoxPredictions(boxes[keep].detach(), scores[keep].detach(), labels[keep], voxel_batch[keep])

    def _select_proposals(self, stage1: BoxPredictions, targets: Targets | None) -> BoxPredictions:
        """Proposals for group correction.

        Test: stage-1 boxes above the score threshold, NMS, at most max_proposals per sample. Training: the
        top train_proposals stage-1 boxes (train_mode "topk") or the test path capped at train_proposals
        ("nms": stage 2 learns on the proposals it will see), plus jittered copies of every ground truth.
        """
        cc = self.cfg.correction
        boxes, scores, labels, batch = (
            stage1.boxes.detach(),
            stage1.scores.detach(),
            stage1.labels,
            stage1.batch,
        )
        if targets is not None and self.training:
            if cc.train_mode == "nms":
                pred = self._nms_proposals(boxes, scores, labels, batch, cc.train_proposals)
            else:
                keep = rank_within(batch, scores) < cc.train_proposals
                pred = BoxPredictions(boxes[keep], scores[keep], labels[keep], batch[keep])
            gt = targets.boxes.repeat(cc.gt_jitter_copies, 1)  # [M*c, 7]
            dev = gt.device
            noise = torch.randn(len(gt), 7, device=dev)
            if cc.jitter_scaled:
                centre = noise[:, :3] * gt[:, 3:6] * torch.tensor([0.1, 0.1, 0.05], device=dev)
            else:
                centre = noise[:, :3] * 0.2 * torch.tensor([1.0, 1.0, 0.5], device=dev)
            size = gt[:, 3:6] * torch.exp(noise[:, 3:6] * 0.05)
            jittered = torch.cat([gt[:, :3] + centre, size, gt[:, 6:] + noise[:, 6:] * 0.1], 1)
            return BoxPredictions(
                torch.cat([pred.boxes, jittered]),
                torch.cat([pred.scores, torch.ones(len(gt), device=dev)]),
                torch.cat([pred.labels, targets.labels.repeat(cc.gt_jitter_copies)]),
                torch.cat([pred.batch, targets.box_batch.repeat(cc.gt_jitter_copies)]),
            )
        return self._nms_proposals(boxes, scores, labels, batch, cc.max_proposals)

    def _nms_proposals(
        self, boxes: Tensor, scores: Tensor, labels: Tensor, batch: Tensor, cap: int
    ) -> BoxPredictions:
        """Stage-1 boxes above the score threshold, per-sample per-class NMS, at most cap per sample."""
        keep = scores > self.cfg.test.score_thresh
        boxes, scores, labels, batch = boxes[keep], scores[keep], labels[keep], batch[keep]
        kept = batched_nms_bev(boxes, scores, batch * self.cfg.num_classes + labels, self.cfg.test.nms_iou)
        kept = kept[rank_within(batch[kept], scores[kept]) < cap]
        return BoxPredictions(boxes[kept], scores[kept], labels[kept], batch[kept])

    def _final_nms(self, preds: BoxPredictions, rank_scores: Tensor | None = None) -> BoxPredictions:
        """Per-sample, per-class rotated BEV NMS, then at most max_det boxes per sample."""
        t = self.cfg.test
        keep = preds.scores > (t.score_thresh if rank_scores is None else -1.0)
        if t.ego_radius > 0:
            # no object can sit on the sensor: boxes there are the vehicle's own returns
            keep &= preds.boxes[:, 0] ** 2 + preds.boxes[:, 1] ** 2 >= t.ego_radius**2
        boxes, scores, labels, batch = (
            preds.boxes[keep],
            preds.scores[keep],
            preds.labels[keep],
            preds.batch[keep],
        )
        rank = scores if rank_scores is None else rank_scores[keep]
        kept = batched_nms_bev(
            boxes.detach(), rank.detach(), batch * self.cfg.num_classes + labels, t.nms_iou
        )
        kept = kept[rank_within(batch[kept], scores[kept]) < t.max_det]
        order = torch.argsort(batch[kept] * 4 - scores[kept].detach().clamp(0, 1), stable=True)
        kept = kept[order]
        return BoxPredictions(boxes[kept], scores[kept], labels[kept], batch[kept])
