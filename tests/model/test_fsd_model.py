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


def test_empty_and_tiny_inputs():
    from fsd.model.types import PointBatch

    model = FSD(TINY).eval()
    for n in (0, 1, 5):
        pts = torch.rand(n, 4) * 10
        with torch.no_grad():
            out = model(PointBatch(pts, torch.zeros(n, dtype=torch.long), 1))
        assert out.boxes.shape == (len(out.scores), 7)
