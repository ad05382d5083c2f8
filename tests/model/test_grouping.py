"""Foreground selection caps: the highest scores of each sample, the same alone or in a batch."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from fsd.config import GroupingConfig
from fsd.model.grouping import foreground_mask


def test_cap_keeps_each_samples_top_scores():
    torch.manual_seed(0)
    scores = torch.rand(3000)
    batch = torch.sort(torch.randint(0, 3, (3000,))).values
    cfg = replace(GroupingConfig(), score_thresh=(0.2,) * 5, max_fg_per_class=250)
    got = foreground_mask(scores, batch, 0, cfg, step=None)
    expected = []
    for s in range(3):
        own = torch.nonzero((batch == s) & (scores > 0.2)).flatten()
        expected.append(own[torch.argsort(scores[own], descending=True)[:250]])
    assert torch.equal(got, torch.sort(torch.cat(expected)).values)
    alone = foreground_mask(scores[batch == 1], batch[batch == 1], 0, cfg, step=None)
    offset = int(torch.nonzero(batch == 1)[0])
    assert torch.equal(alone + offset, got[batch[got] == 1])


def test_group_cap_keeps_the_best_scored_groups_not_the_largest():
    from fsd.model.grouping import group_points

    # one class; a large low-score cluster at x=0 and a small high-score cluster at x=10, one sample
    big = torch.zeros(40, 3)
    big[:, 0] = torch.linspace(-0.1, 0.1, 40)
    small = torch.zeros(6, 3)
    small[:, 0] = 10 + torch.linspace(-0.05, 0.05, 6)
    xyz = torch.cat([big, small])
    scores = torch.zeros(46, 5)
    scores[:40, 0] = 0.5
    scores[40:, 0] = 0.9
    offsets = torch.zeros(46, 5, 3)
    cfg = replace(GroupingConfig(), score_thresh=(0.3,) * 5, max_groups=1, cap_by="score")
    groups = group_points(xyz, torch.zeros(46, dtype=torch.long), scores, offsets, cfg, step=None)
    assert groups.num_groups == 1
    assert torch.equal(torch.sort(groups.point_idx).values, torch.arange(40, 46))
    by_size = group_points(
        xyz, torch.zeros(46, dtype=torch.long), scores, offsets, replace(cfg, cap_by="size"), None
    )
    assert torch.equal(torch.sort(by_size.point_idx).values, torch.arange(40))
    uncapped = group_points(
        xyz, torch.zeros(46, dtype=torch.long), scores, offsets, replace(cfg, max_groups=5), None
    )
    assert uncapped.num_groups == 2


def test_min_group_points_drops_small_groups_of_the_named_classes_before_the_cap():
    from fsd.model.grouping import group_points

    # class 0 (car): a 40-point cluster at x=0 and a 4-point one at x=10; class 3 (pedestrian): 4 points at x=20
    xyz = torch.zeros(48, 3)
    xyz[:40, 0] = torch.linspace(-0.1, 0.1, 40)
    xyz[40:44, 0] = 10 + torch.linspace(-0.05, 0.05, 4)
    xyz[44:, 0] = 20 + torch.linspace(-0.01, 0.01, 4)
    scores = torch.zeros(48, 5)
    scores[:40, 0] = 0.5
    scores[40:44, 0] = 0.9  # the small car group has the best mean score
    scores[44:, 3] = 0.4  # below the big car group's mean score
    batch = torch.zeros(48, dtype=torch.long)
    offsets = torch.zeros(48, 5, 3)
    cfg = replace(GroupingConfig(), score_thresh=(0.3,) * 5, cap_by="score", max_groups=1)
    assert torch.equal(torch.sort(group_points(xyz, batch, scores, offsets, cfg, None).point_idx).values,
                       torch.arange(40, 44))  # fmt: skip
    # the small car group is dropped, so the cap of 1 keeps the big one
    small_cars = replace(cfg, min_group_points=(5, 5, 5, 0, 0))
    got = group_points(xyz, batch, scores, offsets, small_cars, None)
    assert got.num_groups == 1 and torch.equal(torch.sort(got.point_idx).values, torch.arange(40))
    # without the cap: both the big car group and the pedestrian group stay, and only the small car group goes
    got = group_points(xyz, batch, scores, offsets, replace(small_cars, max_groups=10), None)
    assert got.num_groups == 2
    assert torch.equal(torch.sort(got.point_idx).values, torch.cat([torch.arange(40), torch.arange(44, 48)]))
    assert sorted(got.group_class.tolist()) == [0, 3]
    # off (the default): nothing is dropped
    assert group_points(xyz, batch, scores, offsets, replace(cfg, max_groups=10), None).num_groups == 3


def _near_and_far(offset_voxel: int = 0):
    """One frame: a dense near object (20 voxels x 60 points, high scores) and 300 sparse far points, one per
    voxel (lower scores)."""
    near_vox = torch.arange(20).repeat_interleave(60)  # [1200]
    far_vox = 100 + torch.arange(300)  # [300]
    voxel = torch.cat([near_vox, far_vox]) + offset_voxel
    scores = torch.cat([torch.full((1200,), 0.99), torch.full((300,), 0.6)])
    return scores, voxel


def test_voxel_cap_thins_dense_objects_and_keeps_sparse_ones_whole():
    scores, voxel = _near_and_far()
    batch = torch.zeros(1500, dtype=torch.long)
    cfg = replace(GroupingConfig(), score_thresh=(0.3,) * 5, max_fg_per_class=500)
    by_score = foreground_mask(scores, batch, 0, cfg, step=None)
    assert int((by_score >= 1200).sum()) == 0  # the score cap gives the whole cap to the near object
    got = foreground_mask(scores, batch, 0, replace(cfg, fg_cap="voxel"), None, voxel)
    assert len(got) <= 500
    assert torch.equal(got[got >= 1200], torch.arange(1200, 1500))  # every sparse point kept
    per_voxel = torch.bincount(voxel[got[got < 1200]], minlength=20)
    assert int(per_voxel.min()) == int(per_voxel.max()) == 8  # 20 x 8 + 300 fits 500; 20 x 16 + 300 does not
    # a frame keeps the same points alone and after another frame in a batch
    s2, v2 = _near_and_far(offset_voxel=1000)
    both = foreground_mask(
        torch.cat([s2, scores]),
        torch.cat([torch.zeros(1500, dtype=torch.long), torch.ones(1500, dtype=torch.long)]),
        0,
        replace(cfg, fg_cap="voxel"),
        None,
        torch.cat([v2, voxel + 5000]),
    )
    assert torch.equal(both[both >= 1500] - 1500, got)
    # under the cap nothing is thinned; without voxel ids the voxel cap refuses
    assert (
        len(
            foreground_mask(
                scores, batch, 0, replace(cfg, fg_cap="voxel", max_fg_per_class=2000), None, voxel
            )
        )
        == 1500
    )
    with pytest.raises(ValueError, match="voxel"):
        foreground_mask(scores, batch, 0, replace(cfg, fg_cap="voxel"), None)


def test_min_group_points_needs_one_entry_per_class():
    from fsd.config import FSDConfig

    with pytest.raises(ValueError, match="min_group_points"):
        FSDConfig(grouping=replace(GroupingConfig(), min_group_points=(5,)))
    assert FSDConfig(
        grouping=replace(GroupingConfig(), min_group_points=(5, 5, 5, 0, 0))
    ).grouping.min_group_points
