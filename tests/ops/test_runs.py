"""Key packing, ranks within runs and chunked range expansion (fsd/ops/runs.py) against plain loops."""

from __future__ import annotations

import pytest
import torch

from fsd.ops.runs import expand_ranges, pack_keys, rank_in_runs, rank_within


def test_pack_keys_orders_like_tuples_and_refuses_overflow():
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 8, (200,), generator=g)
    b = torch.randint(0, 1 << 20, (200,), generator=g)
    c = torch.randint(0, 1 << 20, (200,), generator=g)
    key = pack_keys([(a, 3), (b, 20), (c, 20)])
    tuples = sorted(range(200), key=lambda i: (int(a[i]), int(b[i]), int(c[i])))
    assert torch.argsort(key, stable=True).tolist() == sorted(range(200), key=lambda i: tuples.index(i))
    with pytest.raises(ValueError, match="field 1 spans"):
        pack_keys([(a, 3), (b + (1 << 20), 20)])
    with pytest.raises(ValueError, match="field 0 spans"):
        pack_keys([(a - 1, 3)])
    with pytest.raises(ValueError, match="64 bits"):
        pack_keys([(a, 32), (b, 32)])


def test_rank_within_matches_a_loop():
    g = torch.Generator().manual_seed(1)
    keys = torch.randint(0, 7, (300,), generator=g)
    scores = torch.randint(0, 20, (300,), generator=g).float()  # many ties
    got = rank_within(keys, scores)
    for k in range(7):
        idx = [i for i in range(300) if keys[i] == k]
        ranked = sorted(idx, key=lambda i: (-float(scores[i]), i))
        assert [int(got[i]) for i in ranked] == list(range(len(ranked)))
    assert rank_within(keys[:0], scores[:0]).numel() == 0


def test_rank_in_runs_and_expand_ranges():
    run_id, rank, counts = rank_in_runs(torch.tensor([2, 2, 5, 7, 7, 7]))
    assert run_id.tolist() == [0, 0, 1, 2, 2, 2] and rank.tolist() == [0, 1, 0, 0, 1, 2]
    assert counts.tolist() == [2, 1, 3]
    start = torch.tensor([0, 10, 3, 7])
    count = torch.tensor([2, 0, 3, 1])
    want = [(q, int(start[q]) + j) for q in range(4) for j in range(int(count[q]))]
    for chunk in (1, 2, 100):
        got = [
            (int(q), int(c))
            for qs, cs in expand_ranges(start, count, chunk)
            for q, c in zip(qs, cs, strict=True)
        ]
        assert got == want
