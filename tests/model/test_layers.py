"""LinNormAct: the folded BatchNorm of eval mode equals Linear -> BatchNorm -> activation; split parts equal the concat."""

from __future__ import annotations

import pytest
import torch

from fsd.config import PRESETS, config_from_dict, config_to_dict
from fsd.model.layers import LinNormAct
from fsd.model.voxel_encoder import DynamicVoxelEncoder


def _trained_bn(layer: LinNormAct) -> LinNormAct:
    """Give the BatchNorm non-trivial running statistics and affine parameters."""
    with torch.no_grad():
        bn = layer[1]
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-0.5, 0.5)
    return layer.eval()


@pytest.mark.parametrize("act", ["relu", "gelu"])
def test_folded_batchnorm_matches_unfolded(act):
    torch.manual_seed(0)
    layer = _trained_bn(LinNormAct(10, 16, act, norm="bn"))
    x = torch.randn(300, 10)
    expected = layer[2](layer[1](layer[0](x)))  # the three modules one after another
    weight, bias, folded = layer.fused()
    assert folded and bias is not None
    torch.testing.assert_close(layer(x), expected, atol=1e-5, rtol=1e-5)
    ids = torch.randint(0, 20, (300,))
    g = torch.randn(20, 4)
    parts = layer.forward_parts([(x[:, :6], None), (g, ids)])
    full = torch.cat([x[:, :6], g[ids]], dim=1)
    torch.testing.assert_close(parts, layer[2](layer[1](layer[0](full))), atol=1e-5, rtol=1e-5)
    layer.train()
    assert layer.fused()[2] is False  # training uses batch statistics, nothing folded


def test_voxel_encoder_bn_eval_equals_explicit_concat():
    torch.manual_seed(1)
    enc = DynamicVoxelEncoder(4, (8, 16), norm="bn")
    for layer in enc.layers:
        _trained_bn(layer)
    enc.eval()
    n, v = 500, 40
    points = torch.randn(n, 4) * 3
    p2v = torch.randint(0, v, (n,))
    p2v[:v] = torch.arange(v)
    centers = torch.randn(v, 3)
    got = enc(points, p2v, centers, v)
    mean = torch.zeros(v, 3).index_add_(0, p2v, points[:, :3]) / torch.bincount(p2v, minlength=v)[:, None]
    inp = torch.cat(
        [
            points[:, :3] * enc.xyz_scale,
            points[:, 3:],
            points[:, :3] - mean[p2v],
            points[:, :3] - centers[p2v],
        ],
        1,
    )
    first, second = enc.layers
    h = first[2](first[1](first[0](inp)))
    pooled = torch.full((v, 8), -torch.inf).scatter_reduce(0, p2v[:, None].expand(-1, 8), h, "amax")
    h2 = second[2](second[1](second[0](torch.cat([h, pooled[p2v]], 1))))
    expected = torch.full((v, 16), -torch.inf).scatter_reduce(0, p2v[:, None].expand(-1, 16), h2, "amax")
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)


def test_old_checkpoint_configs_without_norm_field_load_as_layernorm():
    data = config_to_dict(PRESETS["cpu"])
    assert config_from_dict(data).voxel.norm == "bn"
    del data["voxel"]["norm"], data["head"]["norm"]
    old = config_from_dict(data)
    assert old.voxel.norm == "ln" and old.head.norm == "ln"


def test_chunked_seg_head_equals_unchunked():
    from fsd.model.seg_vote_head import SegVoteHead

    torch.manual_seed(2)
    head = SegVoteHead(16 + 3, (12, 12), 5, norm="bn")
    for layer in head.mlp:
        _trained_bn(layer)
    head.eval()
    voxel = torch.randn(50, 16)
    p2v = torch.randint(0, 50, (1000,))
    offset = torch.randn(1000, 3)
    parts = [(voxel, p2v), (offset, None)]
    with torch.no_grad():
        seg_c, vote_c = head.forward_parts(parts, chunk=128)  # 8 chunks, the last one partial
    with torch.enable_grad():
        seg_f, vote_f = head.forward_parts(parts)  # autograd on: the unchunked path
    torch.testing.assert_close(seg_c, seg_f.detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(vote_c, vote_f.detach(), atol=1e-5, rtol=1e-5)
    assert vote_c.shape == (1000, 5, 3)
