"""Equation-level oracles: SIR (Eq. 1-2) against a per-group loop, and group correction's enlarged proposals.

These pin the paper's equations, so zeroing SIR's broadcast term or dropping the proposal enlargement fails.
"""

from __future__ import annotations

import torch

from fsd.config import CorrectionConfig
from fsd.model.group_correction import GEOMETRY_CHANNELS, GroupCorrection
from fsd.model.sir import SIR


def _sir_oracle(
    sir: SIR, raw: torch.Tensor, feats: torch.Tensor, rel: torch.Tensor, ids: torch.Tensor, g: int
):
    """Eq. 1-2 written out with a Python loop over groups (concat gate)."""
    group_feats = []
    for layer in sir.layers:
        x = torch.cat([raw, feats], dim=1)
        h1 = layer.lin1(torch.cat([x, rel], dim=1))  # F'_l = LNA(CAT(F_l, X - p_avg(X')[I]))
        g1 = torch.stack([h1[ids == j].max(dim=0).values for j in range(g)])  # p_max(F'_l, I)
        h2 = layer.lin2(torch.cat([h1, g1[ids]], dim=1))  # F_{l+1} = LNA(CAT(F'_l, p_max(F'_l, I)[I]))
        g2 = torch.stack([h2[ids == j].max(dim=0).values for j in range(g)])
        group_feats.append(torch.cat([g1, g2], dim=1))
        feats = h2
    return feats, torch.cat(group_feats, dim=1)


def test_sir_matches_the_per_group_equations():
    torch.manual_seed(0)
    sir = SIR(4, 6, 3, 16, 3, "concat").eval()
    p, g = 60, 5
    ids = torch.randint(0, g, (p,))
    ids[:g] = torch.arange(g)  # every group non-empty
    raw, feats, rel = torch.randn(p, 4), torch.randn(p, 6), torch.randn(p, 3)
    got_points, got_groups = sir(raw, feats, rel, ids, g)
    want_points, want_groups = _sir_oracle(sir, raw, feats, rel, ids, g)
    torch.testing.assert_close(got_points, want_points, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_groups, want_groups, atol=1e-5, rtol=1e-5)
    # the broadcast term matters: other groups' members change a point's features
    moved = feats.clone()
    moved[ids == 1] += 3.0
    changed, _ = sir(raw, moved, rel, ids, g)
    member_of_1 = torch.nonzero(ids == 1).flatten()
    assert not torch.allclose(changed[member_of_1], got_points[member_of_1])


def test_group_correction_gathers_the_enlarged_proposal():
    torch.manual_seed(0)
    cfg = CorrectionConfig(width=16, num_layers=2, head_hidden=16, enlarge=0.5, max_points_per_box=64)
    corr = GroupCorrection(4, 5, cfg, "concat").eval()
    box = torch.tensor([[0.0, 0.0, 1.0, 4.0, 2.0, 1.5, 0.0]])
    xyz = torch.tensor(
        [
            [0.0, 0.0, 1.0],  # inside
            [2.2, 0.0, 1.0],  # in the 0.25 m margin beyond the front face (enlarge 0.5 adds 0.25 per side)
            [0.0, 1.2, 1.0],  # in the margin beyond the side
            [2.4, 0.0, 1.0],  # outside the enlarged box
        ]
    )
    seen: list[torch.Tensor] = []

    def feats(idx: torch.Tensor) -> torch.Tensor:
        seen.append(idx)
        return torch.zeros(len(idx), 5)

    raw = torch.zeros(4, 4)
    with torch.no_grad():
        res, iou, nonempty = corr(
            xyz, raw, feats, torch.zeros(4, dtype=torch.long), box, torch.zeros(1, dtype=torch.long)
        )
    assert torch.equal(torch.sort(seen[0]).values, torch.tensor([0, 1, 2]))
    assert res.shape == (1, 7) and iou.shape == (1,) and bool(nonempty.all())
    assert GEOMETRY_CHANNELS == 13
