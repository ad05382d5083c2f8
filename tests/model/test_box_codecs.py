"""Box encodings round-trip: stage-1 regression (heading modulo pi), stage-2 residuals, vote codes."""

from __future__ import annotations

import math

import torch

from fsd.model.box_head import decode_box, encode_box
from fsd.model.group_correction import decode_residual, encode_residual, fold_yaw, proposal_geometry
from fsd.model.seg_vote_head import decode_vote, encode_vote


def _random_boxes(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(n, 3, generator=g) * 40 - 20
    size = torch.rand(n, 3, generator=g) * 10 + 0.3
    yaw = torch.rand(n, 1, generator=g) * 2 * math.pi - math.pi
    return torch.cat([centre, size, yaw], dim=1).double()


def _same_heading_mod_pi(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool((fold_yaw(a - b).abs() < 1e-6).all())


def test_stage1_encoding_round_trip_modulo_pi():
    boxes = _random_boxes(50, 0)
    base = boxes[:, :3] + torch.randn(50, 3, dtype=torch.float64)
    back = decode_box(encode_box(boxes, base), base)
    torch.testing.assert_close(back[:, :6], boxes[:, :6])
    assert _same_heading_mod_pi(back[:, 6], boxes[:, 6])


def test_opposite_headings_share_one_target():
    box = _random_boxes(1, 1)
    flipped = box.clone()
    flipped[:, 6] = box[:, 6] + math.pi
    base = box[:, :3]
    torch.testing.assert_close(encode_box(box, base), encode_box(flipped, base))


def test_residual_round_trip():
    gt = _random_boxes(40, 2)
    rois = gt.clone()
    rois[:, :3] += torch.randn(40, 3, dtype=torch.float64) * 0.5
    rois[:, 3:6] *= torch.exp(torch.randn(40, 3, dtype=torch.float64) * 0.1)
    rois[:, 6] += torch.randn(40, dtype=torch.float64) * 0.3
    back = decode_residual(encode_residual(gt, rois), rois)
    torch.testing.assert_close(back[:, :6], gt[:, :6])
    assert _same_heading_mod_pi(back[:, 6], gt[:, 6])


def test_vote_code_round_trip_and_sqrt_compression():
    offsets = torch.randn(100, 5, 3, dtype=torch.float64) * 5
    torch.testing.assert_close(decode_vote(encode_vote(offsets)), offsets)
    assert torch.allclose(encode_vote(torch.tensor([4.0, -9.0])), torch.tensor([2.0, -3.0]))


def test_proposal_geometry_faces_and_margin():
    box = torch.tensor([[1.0, 2.0, 1.0, 4.0, 2.0, 2.0, math.pi / 2]])
    inside = torch.tensor([[1.0, 3.5, 1.0]])  # 1.5 m along the heading (+y after the rotation)
    geom = proposal_geometry(inside, box, 0.5)
    torch.testing.assert_close(geom[0, :3], torch.tensor([1.5, 0.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(geom[0, 3:9], torch.tensor([0.5, 1.0, 1.0, 3.5, 1.0, 1.0]), atol=1e-6, rtol=0)
    assert geom[0, 9] == 0
    outside = torch.tensor([[1.0, 4.2, 1.0]])
    assert proposal_geometry(outside, box, 0.5)[0, 9] == 1


def _with_direction(reg: torch.Tensor, yaw: torch.Tensor, gain: float = 1.0) -> torch.Tensor:
    """A stage-1 regression [G, 10]: the modulo-pi code plus a direction vector along yaw."""
    return torch.cat([reg, gain * torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=1)], dim=1)


def test_direction_channels_recover_the_full_heading():
    boxes = _random_boxes(200, 3)
    base = boxes[:, :3]
    reg = _with_direction(encode_box(boxes, base), boxes[:, 6])
    back = decode_box(reg, base)
    err = torch.remainder(back[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-6
    assert bool(((back[:, 6] >= -math.pi) & (back[:, 6] < math.pi)).all())
    # the opposite direction vector flips every box by pi, and nothing else
    flipped = decode_box(_with_direction(encode_box(boxes, base), boxes[:, 6] + math.pi), base)
    torch.testing.assert_close(flipped[:, :6], back[:, :6])
    assert bool((fold_yaw(flipped[:, 6] - back[:, 6]).abs() < 1e-6).all())
    assert bool(((flipped[:, 6] - back[:, 6]).abs() > 3.0).all())


def test_direction_loss_has_no_bin_boundary():
    from fsd.model.box_head import direction_loss

    yaw = torch.linspace(-math.pi, math.pi, 101, dtype=torch.float64)[:-1]
    reg = torch.zeros(100, 10, dtype=torch.float64)
    aligned = _with_direction(reg[:, :8], yaw, gain=5.0)
    opposite = _with_direction(reg[:, :8], yaw + math.pi, gain=5.0)
    per_box_aligned = torch.stack([direction_loss(aligned[i : i + 1], yaw[i : i + 1]) for i in range(100)])
    per_box_opposite = torch.stack([direction_loss(opposite[i : i + 1], yaw[i : i + 1]) for i in range(100)])
    # the same small loss for every heading, including the +-pi/2 axis boundary, and large when reversed
    torch.testing.assert_close(per_box_aligned, per_box_aligned[:1].expand(100))
    assert float(per_box_aligned.max()) < 0.01 < 4.9 < float(per_box_opposite.min())


def test_reversed_logit_turns_the_refined_box_around():
    from fsd.model.group_correction import reversed_target

    rois = _random_boxes(40, 5)
    gt = rois.clone()
    gt[:20, 6] = rois[:20, 6] + math.pi  # the first half points backwards
    gt[:, 6] = torch.remainder(gt[:, 6] + math.pi, 2 * math.pi) - math.pi
    flip = reversed_target(gt[:, 6], rois[:, 6])
    assert flip[:20].eq(1).all() and flip[20:].eq(0).all()
    res = torch.cat([encode_residual(gt, rois), (flip * 2 - 1)[:, None]], dim=1)  # [R, 8]
    back = decode_residual(res, rois)
    err = torch.remainder(back[:, 6] - gt[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-6
    torch.testing.assert_close(back[:, :6], gt[:, :6])
