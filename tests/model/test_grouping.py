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
