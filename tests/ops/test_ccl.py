"""Connected components of voted centres against a brute-force radius graph + scipy csgraph."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components as csgraph_cc

from fsd.ops import ccl
from fsd.ops.ccl import connected_components


def _oracle(xy: np.ndarray, group: np.ndarray, radius: float) -> np.ndarray:
    """First-occurrence labels of the brute-force graph (same float64 distance test as the op)."""
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)
    adj = (d2 < radius * radius) & (group[:, None] == group[None, :])
    _, comp = csgraph_cc(csr_matrix(adj), directed=False)
    mapping: dict[int, int] = {}
    return np.array([mapping.setdefault(c, len(mapping)) for c in comp], dtype=np.int64)


def _clustered(seed: int, n: int, dim: int, num_groups: int):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-10, 10, size=(max(1, n // 15), dim))
    xy = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 0.4, size=(n, dim))
    xy[: n // 10] = rng.uniform(-10, 10, size=(n // 10, dim))
    group = rng.integers(0, num_groups, n)
    return xy, group


@pytest.mark.parametrize("method", ["scipy", "torch"])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("radius", [0.05, 0.3, 0.6, 1.5])
@pytest.mark.parametrize("num_groups", [1, 3])
def test_matches_brute_force(method, dim, radius, num_groups):
    xy, group = _clustered(int(radius * 100) + dim + num_groups, 400, dim, num_groups)
    labels, num = connected_components(
        torch.from_numpy(xy).float(), torch.from_numpy(group), radius, method=method
    )
    expected = _oracle(xy.astype(np.float32).astype(np.float64), group, radius)
    assert labels.dtype == torch.int64
    assert num == expected.max() + 1
    np.testing.assert_array_equal(labels.numpy(), expected)


@pytest.mark.parametrize("seed", range(6))
def test_random_small_both_methods_agree(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(1, 60))
    xy = rng.uniform(0, 3, size=(n, 2))
    group = rng.integers(0, 2, n)
    radius = float(rng.uniform(0.1, 1.0))
    expected = _oracle(xy, group, radius)
    for method in ("scipy", "torch", "auto"):
        labels, num = connected_components(torch.from_numpy(xy), torch.from_numpy(group), radius, method)
        np.testing.assert_array_equal(labels.numpy(), expected)
        assert num == expected.max() + 1


def test_strict_radius_and_group_separation():
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 0.5]], dtype=torch.float64)
    group = torch.tensor([0, 0, 0, 1])
    for method in ("scipy", "torch"):
        labels, num = connected_components(xy, group, 1.0, method)  # distance exactly 1.0: not linked
        assert labels.tolist() == [0, 1, 1, 2] and num == 3


@pytest.mark.parametrize("method", ["scipy", "torch"])
def test_empty_and_single(method):
    labels, num = connected_components(torch.zeros(0, 2), torch.zeros(0, dtype=torch.int64), 0.5, method)
    assert labels.shape == (0,) and num == 0
    labels, num = connected_components(torch.ones(1, 3), torch.zeros(1, dtype=torch.int64), 0.5, method)
    assert labels.tolist() == [0] and num == 1


def test_torch_chunking_is_exact(monkeypatch):
    monkeypatch.setattr(ccl, "MAX_CANDIDATES_PER_CHUNK", 7)
    xy, group = _clustered(9, 300, 2, 2)
    labels, _ = connected_components(torch.from_numpy(xy), torch.from_numpy(group), 0.5, "torch")
    np.testing.assert_array_equal(labels.numpy(), _oracle(xy, group, 0.5))


def test_long_chain_converges():
    xy = torch.stack([torch.arange(500, dtype=torch.float64) * 0.1, torch.zeros(500, dtype=torch.float64)], 1)
    perm = torch.randperm(500, generator=torch.Generator().manual_seed(0))
    for method in ("scipy", "torch"):
        labels, num = connected_components(xy[perm], torch.zeros(500, dtype=torch.int64), 0.15, method)
        assert num == 1 and bool((labels == 0).all())
