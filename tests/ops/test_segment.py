"""Segment reductions against Python-loop oracles."""

from __future__ import annotations

import pytest
import torch

from fsd.ops.segment import broadcast, segment_count, segment_max, segment_mean, segment_sum, unique_ids


def _loop(values: torch.Tensor, ids: torch.Tensor, num: int, how: str) -> torch.Tensor:
    out = torch.zeros(num, values.shape[1], dtype=values.dtype)
    for s in range(num):
        rows = values[ids == s]
        if len(rows) == 0:
            continue
        out[s] = {"max": rows.max(0).values, "sum": rows.sum(0), "mean": rows.mean(0)}[how]
    return out


@pytest.mark.parametrize("n,c,s", [(0, 3, 4), (1, 2, 1), (1, 2, 3), (50, 4, 7), (200, 1, 30)])
@pytest.mark.parametrize("how", ["max", "sum", "mean"])
def test_forward_matches_loop(n, c, s, how):
    g = torch.Generator().manual_seed(n * 31 + c + s)
    values = torch.randn(n, c, generator=g, dtype=torch.float64)
    ids = torch.randint(0, s, (n,), generator=g)
    fn = {"max": segment_max, "sum": segment_sum, "mean": segment_mean}[how]
    got = fn(values, ids, s)
    assert got.shape == (s, c) and got.dtype == values.dtype
    torch.testing.assert_close(got, _loop(values, ids, s, how))


def test_max_empty_segment_is_zero_not_inf():
    values = torch.tensor([[-3.0, -5.0]])
    out = segment_max(values, torch.tensor([2]), 4)
    assert torch.equal(out, torch.tensor([[0.0, 0.0], [0.0, 0.0], [-3.0, -5.0], [0.0, 0.0]]))


@pytest.mark.parametrize("how", ["max", "mean", "sum"])
def test_gradcheck(how):
    g = torch.Generator().manual_seed(3)
    values = torch.randn(40, 3, generator=g, dtype=torch.float64, requires_grad=True)
    ids = torch.randint(0, 9, (40,), generator=g)
    fn = {"max": segment_max, "sum": segment_sum, "mean": segment_mean}[how]
    assert torch.autograd.gradcheck(lambda v: fn(v, ids, 10), (values,))


def test_max_backward_one_argmax_row_on_ties():
    values = torch.tensor([[1.0, 2.0], [1.0, 0.0], [0.5, 2.0], [7.0, 7.0]], requires_grad=True)
    ids = torch.tensor([0, 0, 0, 2])
    out = segment_max(values, ids, 3)
    grad = torch.tensor([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    out.backward(grad)
    # Ties: channel 0 rows 0,1 tie -> row 0 only; channel 1 rows 0,2 tie -> row 0 only. Empty segment 1: nowhere.
    expected = torch.tensor([[10.0, 20.0], [0.0, 0.0], [0.0, 0.0], [50.0, 60.0]])
    assert torch.equal(values.grad, expected)


def test_max_backward_matches_loop_oracle():
    g = torch.Generator().manual_seed(5)
    values = torch.randn(100, 5, generator=g, requires_grad=True)
    ids = torch.randint(0, 12, (100,), generator=g)
    grad = torch.randn(15, 5, generator=g)
    segment_max(values, ids, 15).backward(grad)
    expected = torch.zeros(100, 5)
    for s in range(15):
        rows = (ids == s).nonzero().flatten()
        for ch in range(5):
            if len(rows):
                expected[rows[values[rows, ch].argmax()], ch] = grad[s, ch]
    assert torch.equal(values.grad, expected)


def test_zero_rows_backward():
    values = torch.zeros(0, 4, requires_grad=True)
    out = segment_max(values, torch.zeros(0, dtype=torch.int64), 3)
    out.sum().backward()
    assert values.grad.shape == (0, 4)
    assert torch.equal(out, torch.zeros(3, 4))


def test_count_broadcast_unique():
    ids = torch.tensor([2, 0, 2, 2])
    assert torch.equal(segment_count(ids, 4), torch.tensor([1, 0, 3, 0]))
    assert segment_count(torch.zeros(0, dtype=torch.int64), 2).tolist() == [0, 0]
    pooled = torch.arange(8.0).view(4, 2)
    assert torch.equal(broadcast(pooled, ids), pooled[ids])
    keys = torch.tensor([50, -3, 50, 7, -3], dtype=torch.int64)
    inverse, num, uniq = unique_ids(keys)
    assert num == 3 and uniq.tolist() == [-3, 7, 50]
    assert torch.equal(uniq[inverse], keys)
    inverse, num, uniq = unique_ids(torch.zeros(0, dtype=torch.int64))
    assert num == 0 and inverse.shape == (0,) and uniq.shape == (0,)


def test_broadcast_gradient_accumulates():
    pooled = torch.randn(3, 2, dtype=torch.float64, requires_grad=True)
    ids = torch.tensor([0, 2, 2, 2])
    assert torch.autograd.gradcheck(lambda p: broadcast(p, ids), (pooled,))
