"""The detection-quality recipe of the cpu preset on the tiny model: softmax segmentation over background + K
classes, metric vote loss, full heading, NMS'd training proposals with size-scaled ground-truth jitter, and
the ego exclusion of final boxes."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from fsd_helpers import TINY, batch_of, permissive

from fsd.config import CPU, config_from_dict, config_to_dict
from fsd.model.fsd import FSD
from fsd.model.losses import segmentation_losses
from fsd.model.seg_vote_head import SegVoteHead, encode_vote
from fsd.model.types import BoxPredictions

RECIPE = replace(
    TINY,
    head=replace(TINY.head, seg_loss="softmax", vote_loss="metric"),
    sir=replace(TINY.sir, direction=True),
    correction=replace(TINY.correction, train_mode="nms", gt_jitter_copies=2, jitter_scaled=True),
    test=replace(TINY.test, ego_radius=2.5),
)


def test_cpu_preset_recipe_survives_the_checkpoint_round_trip():
    assert config_from_dict(config_to_dict(CPU)) == CPU
    assert CPU.head.seg_loss == "softmax" and CPU.sir.direction and CPU.correction.train_mode == "nms"


def test_config_sections_keep_their_checkpoint_keys_and_old_names():
    """InferenceConfig and LossConfig (issue 28): the old names TestConfig and LossWeights stay importable, and a
    checkpoint's config dict keeps the field names "test" and "loss", so files written before load unchanged."""
    from fsd.config import InferenceConfig, LossConfig, LossWeights, TestConfig

    assert TestConfig is InferenceConfig and LossWeights is LossConfig
    assert isinstance(CPU.test, InferenceConfig) and isinstance(CPU.loss, LossConfig)
    d = config_to_dict(CPU)
    assert d["test"]["report_thresh"] == CPU.test.report_thresh and d["loss"]["sem"] == CPU.loss.sem
    assert config_from_dict(d).test == CPU.test


def test_recipe_losses_and_gradients(small_frames):
    torch.manual_seed(0)
    model = FSD(RECIPE).train()
    assert model.seg_head.seg.out_features == RECIPE.num_classes + 1
    batch, targets = batch_of(small_frames[:2], model.cfg, step=0)
    out = model(batch, targets)
    assert set(out.losses) == {
        "loss_sem",
        "loss_vote",
        "loss_cls",
        "loss_reg",
        "loss_dir",
        "loss_res",
        "loss_iou",
    }
    assert all(torch.isfinite(v) for v in out.losses.values())
    sum(out.losses.values()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing
    model.eval()
    with torch.no_grad():
        dets = FSD(permissive(RECIPE)).eval()(batch)
    assert dets.boxes.shape[1] == 7


def test_softmax_class_scores_are_one_label_per_point():
    head = SegVoteHead(8, (16,), 5, seg_loss="softmax")
    logits = torch.randn(100, 6)
    scores = head.class_scores(logits)
    assert scores.shape == (100, 5)
    torch.testing.assert_close(scores.sum(1) + logits.softmax(1)[:, 5], torch.ones(100))
    # an untrained head says background with probability about 0.99
    with torch.no_grad():
        fresh = head.class_scores(head(torch.randn(50, 8))[0])
    assert float(fresh.sum(1).max()) < 0.05


def test_softmax_seg_loss_is_low_for_correct_labels_and_weights_background_down(small_frames):
    model = FSD(RECIPE).train()
    batch, targets = batch_of(small_frames[:1], model.cfg)
    n, k = 50, RECIPE.num_classes
    xyz = torch.zeros(n, 3)
    point_box = torch.full((n,), -1)
    point_box[:10] = 0
    labels = torch.where(point_box >= 0, targets.labels[0], torch.full_like(point_box, k))
    good = torch.full((n, k + 1), -10.0)
    good[torch.arange(n), labels] = 10.0
    votes = torch.zeros(n, k, 3)
    low = segmentation_losses(model.cfg, good, votes, xyz, point_box, targets)["loss_sem"]
    assert float(low) < 1e-3
    # a wrong background point costs bg_weight times a wrong foreground point
    bad_bg, bad_fg = good.clone(), good.clone()
    bad_bg[20] = good[0]  # background point labelled as the object's class
    bad_fg[0] = good[20]  # object point labelled as background
    l_bg = float(segmentation_losses(model.cfg, bad_bg, votes, xyz, point_box, targets)["loss_sem"])
    l_fg = float(segmentation_losses(model.cfg, bad_fg, votes, xyz, point_box, targets)["loss_sem"])
    assert math.isclose(l_bg / l_fg, RECIPE.head.bg_weight, rel_tol=1e-3)
    # a class weight of 3 on the object's class: its wrong point costs 3 times what it did against background
    c = int(targets.labels[0])
    heavy = replace(
        model.cfg, head=replace(model.cfg.head, class_weight=tuple(3.0 if i == c else 1.0 for i in range(k)))
    )
    l_bg3 = float(segmentation_losses(heavy, bad_bg, votes, xyz, point_box, targets)["loss_sem"])
    l_fg3 = float(segmentation_losses(heavy, bad_fg, votes, xyz, point_box, targets)["loss_sem"])
    assert math.isclose(l_bg3 / l_fg3, RECIPE.head.bg_weight / 3.0, rel_tol=1e-3)
    with pytest.raises(ValueError, match="class_weight"):
        replace(model.cfg, head=replace(model.cfg.head, class_weight=(1.0, 2.0)))
    with pytest.raises(ValueError, match="softmax"):
        replace(model.cfg, head=replace(model.cfg.head, seg_loss="focal", class_weight=(1.0,) * k))


def test_metric_vote_loss_is_size_normalised(small_frames):
    model = FSD(RECIPE).train()
    batch, targets = batch_of(small_frames[:1], model.cfg)
    k = RECIPE.num_classes
    box = targets.boxes[0]
    xyz = box[:3].repeat(2, 1) + torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    point_box = torch.zeros(2, dtype=torch.long)
    exact = torch.zeros(2, k, 3)
    exact[:, targets.labels[0]] = encode_vote(box[:3] - xyz)
    seg = torch.zeros(2, k + 1)
    assert float(segmentation_losses(model.cfg, seg, exact, xyz, point_box, targets)["loss_vote"]) < 1e-6
    off = exact.clone()
    off[:, targets.labels[0], 0] = encode_vote(box[:1] - xyz[:, 0] + 0.5)  # 0.5 m error in x
    scale = max(0.5, 0.5 * math.hypot(float(box[3]), float(box[4])))
    got = float(segmentation_losses(model.cfg, seg, off, xyz, point_box, targets)["loss_vote"])
    assert math.isclose(got, 0.5 / scale, rel_tol=1e-4)


def test_training_proposals_take_the_nms_path_plus_scaled_jitter(small_frames):
    torch.manual_seed(0)
    model = FSD(RECIPE).train()
    batch, targets = batch_of(small_frames[:1], model.cfg)
    # two overlapping stage-1 boxes of one class and one far away: NMS keeps two of three
    boxes = torch.tensor([[5.0, 5, 1, 4, 2, 1.5, 0], [5.1, 5, 1, 4, 2, 1.5, 0], [20.0, 0, 1, 4, 2, 1.5, 0]])
    stage1 = BoxPredictions(
        boxes,
        torch.tensor([0.9, 0.8, 0.7]),
        torch.zeros(3, dtype=torch.long),
        torch.zeros(3, dtype=torch.long),
    )
    rois = model._select_proposals(stage1, targets)
    m = len(targets.boxes)
    assert len(rois.boxes) == 2 + 2 * m
    torch.testing.assert_close(rois.boxes[:2], boxes[[0, 2]])
    jittered = rois.boxes[2:]
    gt = targets.boxes.repeat(2, 1)
    assert torch.equal(rois.labels[2:], targets.labels.repeat(2))
    # centre jitter scales with the box: within 5 sigma of 0.1 x size
    assert bool(((jittered[:, :2] - gt[:, :2]).abs() <= 0.5 * gt[:, 3:5] + 1e-6).all())


def test_final_boxes_on_the_sensor_are_dropped():
    model = FSD(RECIPE).eval()
    boxes = torch.tensor([[1.0, 1, 1, 4, 2, 1.5, 0], [3.0, 0, 1, 4, 2, 1.5, 0], [0.0, -2.4, 1, 4, 2, 1.5, 0]])
    preds = BoxPredictions(
        boxes, torch.tensor([0.9, 0.8, 0.7]), torch.tensor([0, 1, 2]), torch.zeros(3, dtype=torch.long)
    )
    kept = model._final_nms(preds)
    torch.testing.assert_close(kept.boxes, boxes[1:2])
    off = FSD(replace(RECIPE, test=replace(RECIPE.test, ego_radius=0.0))).eval()._final_nms(preds)
    assert len(off.boxes) == 3


def test_forward_stages_exposes_every_stage_and_matches_forward(small_frames):
    cfg = permissive(RECIPE)
    torch.manual_seed(2)
    model = FSD(cfg).eval()
    batch, _ = batch_of(small_frames[:2], cfg)
    with torch.no_grad():
        stages = model.forward_stages(batch)
        out = model(batch)
    assert stages.groups is not None and stages.points is not None and stages.rois is not None
    assert len(stages.stage1.boxes) == stages.groups.num_groups > 0
    assert stages.points.seg_logits.shape == (len(stages.points.points), cfg.num_classes + 1)
    assert len(stages.refined.boxes) <= len(stages.rois.boxes)
    torch.testing.assert_close(stages.detections.boxes, out.boxes)
    torch.testing.assert_close(stages.detections.scores, out.scores)


def test_config_rejects_per_class_settings_that_do_not_match_the_classes():
    import pytest

    with pytest.raises(ValueError, match="grouping.score_thresh has 5 entries for 6 classes"):
        replace(CPU, class_names=(*CPU.class_names, "trailer"))
    with pytest.raises(ValueError, match="correction.pos_iou"):
        replace(CPU, correction=replace(CPU.correction, pos_iou=(0.5,)))


def test_stage2_reversed_logit_trains_and_sees_both_directions(small_frames):
    cfg = replace(RECIPE, correction=replace(RECIPE.correction, direction=True))
    torch.manual_seed(0)
    model = FSD(cfg).train()
    assert model.correction.res.out_features == 7
    batch, targets = batch_of(small_frames[:2], cfg, step=0)
    out = model(batch, targets)
    assert "loss_flip" in out.losses and torch.isfinite(out.losses["loss_flip"])
    sum(out.losses.values()).backward()
    assert model.correction.flip.out.weight.grad.abs().sum() > 0
    # half the jittered ground-truth proposals point backwards
    stage1 = BoxPredictions(
        torch.zeros(0, 7), torch.zeros(0), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    )
    torch.manual_seed(3)
    rois = model._select_proposals(stage1, targets)
    gt = targets.boxes.repeat(cfg.correction.gt_jitter_copies, 1)
    reversed_share = float((torch.cos(rois.boxes[:, 6] - gt[:, 6]) < 0).float().mean())
    assert 0.2 < reversed_share < 0.8


def test_height_profile_shows_which_end_is_the_front():
    from fsd.model.group_correction import height_profile

    # a 4 m car seen in its own frame: a low hood over the front 30%, the cabin behind it
    x = torch.linspace(-1.95, 1.95, 40)
    z = torch.where(
        x > 0.8, torch.tensor(-0.2), torch.tensor(0.7)
    )  # hood top vs roof, relative to the centre
    local = torch.stack([x, torch.zeros(40), z], dim=1)
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0]]).expand(40, 7)
    prof = height_profile(local, box, torch.zeros(40, dtype=torch.long), 1, 10)
    assert prof.shape == (1, 20)
    top = prof[0, :10]
    assert bool((top[:7] > 0.4).all()) and bool((top[8:] < 0).all())  # tall at the back, low at the front
    empty = height_profile(local[:0], box[:0], torch.zeros(0, dtype=torch.long), 2, 10)
    assert bool((empty[:, :10] == -1).all()) and bool((empty[:, 10:] == 0).all())
