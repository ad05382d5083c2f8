"""Foreground selection caps: the highest scores of each sample, the same alone or in a batch."""

from __future__ import annotations

from dataclasses import replace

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
