"""FSD end to end: output contract, gradients to every parameter, batch invariance, variants."""

from __future__ import annotations

import pytest
import torch
from fsd_helpers import TINY, batch_of, permissive

from fsd.model.fsd import FSD


@pytest.mark.parametrize("variant", ["plain", "agg", "nogc", "full"])
def test_losses_present_iff_targets(small_frames, variant):
    model = FSD(TINY.with_variant(variant)).train()
    batch, targets = batch_of(small_frames[:2], model.cfg)
    out = model(batch, targets)
    assert out.losses is not None and len(out.losses) >= 2
    assert all(torch.isfinite(v) for v in out.losses.values())
    expected = {"plain": {"loss_cls", "loss_reg"}, "agg": {"loss_sem", "loss_vote", "loss_cls", "loss_reg"}}
    expected["nogc"] = expected["agg"]
    expected["full"] = expected["agg"] | {"loss_res", "loss_iou"}
    assert set(out.losses) == expected[variant]
    model.eval()
    with torch.no_grad():
        out = model(batch)
    assert out.losses is None
    assert out.boxes.shape[1] == 7 and len(out.boxes) == len(out.scores) == len(out.labels) == len(
        out.det_batch
    )


def test_gradients_reach_every_parameter_of_full(small_frames):
    model = FSD(TINY).train()
    batch, targets = batch_of(small_frames[:2], model.cfg, step=0)  # warm-up: top-k foreground
    out = model(batch, targets)
    sum(out.losses.values()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"no gradient for {missing}"
    zero = [n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() == 0]
    assert len(zero) <= len(list(model.parameters())) // 10, f"all-zero gradients: {zero}"


def _sorted_dets(boxes, scores, labels):
    order = torch.argsort(scores, descending=True)
    return boxes[order], scores[order], labels[order]


@pytest.mark.parametrize("grouping", ["bucket", "flat"])
def test_frame_detections_same_alone_and_in_batch_of_four(small_frames, grouping):
    from dataclasses import replace

    cfg = permissive(TINY)
    cfg = replace(cfg, encoder=replace(cfg.encoder, grouping=grouping))
    torch.manual_seed(1)
    model = FSD(cfg).eval()
    with torch.no_grad():
        full_batch, _ = batch_of(small_frames, cfg)
        out4 = model(full_batch)
        for i in range(4):
            single, _ = batch_of([small_frames[i]], cfg)
            out1 = model(single)
            sel = out4.det_batch == i
            assert int(sel.sum()) == len(out1.boxes) > 0
            b4, s4, l4 = _sorted_dets(out4.boxes[sel], out4.scores[sel], out4.labels[sel])
            b1, s1, l1 = _sorted_dets(out1.boxes, out1.scores, out1.labels)
            torch.testing.assert_close(s4, s1, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(b4, b1, atol=1e-3, rtol=1e-4)
            assert torch.equal(l4, l1)


def _finite(*tensors: torch.Tensor) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def test_empty_and_tiny_inputs():
    from fsd.model.types import PointBatch, Targets

    torch.manual_seed(0)
    model = FSD(permissive(TINY)).eval()  # permissive: any point in range makes groups and boxes
    k = model.cfg.num_classes
    for n in (0, 1, 5):
        pts = torch.rand(n, 4) * 10
        with torch.no_grad():
            out = model(PointBatch(pts, torch.zeros(n, dtype=torch.long), 1))
        assert out.boxes.shape == (len(out.scores), 7)
        assert len(out.labels) == len(out.det_batch) == len(out.scores)
        assert _finite(out.boxes, out.scores) and bool((out.det_batch == 0).all())
    # zero points: zero boxes at every stage, right dtypes
    empty = PointBatch(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), 1)
    with torch.no_grad():
        stages = model.forward_stages(empty)
    assert stages.groups is not None and stages.groups.num_groups == 0
    assert len(stages.stage1.boxes) == len(stages.detections.boxes) == 0
    out = model(empty)
    assert out.boxes.shape == (0, 7) and out.labels.dtype == out.det_batch.dtype == torch.long
    # one point in range: finite per-point outputs and a few finite, in-range detections
    one = PointBatch(torch.tensor([[10.0, 1.0, 0.8, 0.5]]), torch.zeros(1, dtype=torch.long), 1)
    with torch.no_grad():
        stages = model.forward_stages(one)
        out = model(one)
    assert stages.points is not None and _finite(stages.points.seg_logits, stages.points.votes)
    assert 1 <= len(out.boxes) <= k and _finite(out.boxes, out.scores)
    assert bool(((out.scores >= 0) & (out.scores <= 1)).all()) and bool((out.boxes[:, 3:6] > 0).all())
    # training on zero or one point with a box: finite losses, all present
    model.train()
    box = Targets(torch.tensor([[10.0, 1.0, 0.8, 4.0, 2.0, 1.6, 0.0]]), torch.tensor([0]), torch.tensor([0]))
    for batch in (empty, one):
        losses = model(batch, box).losses
        assert losses is not None and len(losses) == 6
        assert all(_finite(v) for v in losses.values()), {n: float(v) for n, v in losses.items()}


def test_empty_batch_member_leaves_the_others_unchanged(small_frames):
    """A sample with no points in the middle of a batch: no boxes for it, the same boxes for the rest."""
    from fsd.model.types import PointBatch

    cfg = permissive(TINY)
    torch.manual_seed(1)
    model = FSD(cfg).eval()
    pair, _ = batch_of(small_frames[:2], cfg)
    gap = PointBatch(pair.points, torch.where(pair.batch_idx == 1, 2, pair.batch_idx), 3)  # sample 1 empty
    with torch.no_grad():
        ref, out = model(pair), model(gap)
    assert int((out.det_batch == 1).sum()) == 0
    for before, after in ((0, 0), (1, 2)):
        sel_ref, sel = ref.det_batch == before, out.det_batch == after
        assert int(sel.sum()) == int(sel_ref.sum()) > 0
        b0, s0, l0 = _sorted_dets(ref.boxes[sel_ref], ref.scores[sel_ref], ref.labels[sel_ref])
        b1, s1, l1 = _sorted_dets(out.boxes[sel], out.scores[sel], out.labels[sel])
        torch.testing.assert_close(s1, s0, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(b1, b0, atol=1e-3, rtol=1e-4)
        assert torch.equal(l1, l0)


def test_flip_bias_turns_only_the_headings_of_its_class(small_frames):
    """InferenceConfig.flip_bias: a large bias for one class never reverses its boxes, a large negative one always does;
    boxes, scores, labels and the other classes' headings stay as they are."""
    import math
    from dataclasses import replace

    base = permissive(TINY)
    base = replace(base, correction=replace(base.correction, direction=True))
    torch.manual_seed(2)
    model = FSD(base).eval()
    batch, _ = batch_of(small_frames[:2], base)
    k = base.num_classes
    outs = {}
    with torch.no_grad():
        for name, b in (("never", 100.0), ("always", -100.0)):
            model.cfg = replace(base, test=replace(base.test, flip_bias=(b,) + (0.0,) * (k - 1)))
            outs[name] = model(batch)
    a, b = outs["never"], outs["always"]
    assert torch.equal(a.labels, b.labels) and torch.equal(a.scores, b.scores)
    torch.testing.assert_close(a.boxes[:, :6], b.boxes[:, :6])
    turn = torch.remainder(b.boxes[:, 6] - a.boxes[:, 6] + math.pi / 2, 2 * math.pi) - math.pi / 2  # [D]
    cls0 = a.labels == 0
    assert int(cls0.sum()) > 0 and int((~cls0).sum()) > 0
    torch.testing.assert_close(turn[cls0], torch.full_like(turn[cls0], math.pi), atol=1e-4, rtol=0)
    torch.testing.assert_close(turn[~cls0], torch.zeros_like(turn[~cls0]), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="flip_bias"):
        replace(base, test=replace(base.test, flip_bias=(0.5,)))


def test_z_clamp_keeps_points_that_cross_the_z_bounds():
    """VoxelConfig.z_clamp: a cloud lifted 1 cm keeps every point (and the same voxels), where the hard z crop
    drops the points that cross z_max; without it the old crop is unchanged."""
    from dataclasses import replace

    from fsd.model.types import PointBatch

    torch.manual_seed(0)
    z_lo, z_hi = TINY.voxel.pc_range[2], TINY.voxel.pc_range[5]
    pts = torch.rand(400, 4) * torch.tensor([20.0, 20.0, 1.0, 1.0])
    pts[:50, 2] = z_hi - 0.005  # tall structure just under the top of the range
    pts[50:60, 2] = z_hi + 3.0  # and above it
    pts[60:70, 2] = z_lo - 0.5  # below the bottom
    lifted = pts.clone()
    lifted[:, 2] += 0.01

    def run(cfg, cloud):
        model = FSD(cfg).eval()
        with torch.no_grad():
            return model.forward_stages(PointBatch(cloud, torch.zeros(len(cloud), dtype=torch.long), 1))

    crop = TINY
    clamp = replace(TINY, voxel=replace(TINY.voxel, z_clamp=True))
    assert run(crop, pts).stats["points"] == 380  # the 20 points outside z are dropped
    assert run(crop, lifted).stats["points"] == 330  # and the lift drops 50 more
    a, b = run(clamp, pts), run(clamp, lifted)
    assert a.stats["points"] == b.stats["points"] == 400
    assert a.stats["voxels"] == b.stats["voxels"]
    assert a.points is not None and float(a.points.points[:, 2].max()) < z_hi
