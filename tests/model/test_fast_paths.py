"""Issue 15 fast paths against their straightforward versions: the class-major softmax, SIR on input parts
(no concatenation), in-place accumulation (values and gradients), and the encoder's in-place scatter."""

from __future__ import annotations

import pytest
import torch

from fsd.model.layers import LinNormAct
from fsd.model.seg_vote_head import SegVoteHead
from fsd.model.sir import SIR


def test_softmax_class_scores_equal_row_softmax():
    torch.manual_seed(0)
    head = SegVoteHead(8, (8,), 5, seg_loss="softmax")
    logits = torch.randn(1000, 6) * 4
    got = head.class_scores(logits)
    torch.testing.assert_close(got, logits.softmax(dim=1)[:, :5], atol=1e-6, rtol=1e-6)
    assert got.shape == (1000, 5)
    torch.testing.assert_close(got[:, 2], logits.softmax(dim=1)[:, 2], atol=1e-6, rtol=1e-6)


def _sir_reference(sir: SIR, raw: torch.Tensor, feats: torch.Tensor, rel, ids, g: int):
    """Eq. 1-2 with explicit concatenations and a plain scatter max."""

    def pmax(h):
        return torch.full((g, h.shape[1]), -torch.inf).scatter_reduce(0, ids[:, None].expand_as(h), h, "amax")

    group = []
    for layer in sir.layers:
        h1 = layer.lin1(torch.cat([raw, feats, rel], dim=1))
        g1 = pmax(h1)
        h2 = layer.lin2(torch.cat([h1, g1[ids]], dim=1))
        g2 = pmax(h2)
        group.append(torch.cat([g1, g2], dim=1))
        feats = h2
    return feats, torch.cat(group, dim=1)


@pytest.mark.parametrize("as_parts", [False, True])
def test_sir_on_parts_equals_concatenated_input(as_parts):
    torch.manual_seed(1)
    sir = SIR(4, 10, 3, 16, 3, "concat")
    p, g = 400, 30
    raw, rel = torch.randn(p, 4), torch.randn(p, 3)
    voxel, p2v = torch.randn(50, 6), torch.randint(0, 50, (p,))
    rest = torch.randn(p, 4)
    ids = torch.randint(0, g, (p,))
    ids[:g] = torch.arange(g)
    feats = torch.cat([voxel[p2v], rest], dim=1)
    inp = [(voxel, p2v), (rest, None)] if as_parts else feats
    got_points, got_groups = sir(raw, inp, rel, ids, g)
    ref_points, ref_groups = _sir_reference(sir, raw, feats, rel, ids, g)
    torch.testing.assert_close(got_points, ref_points, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_groups, ref_groups, atol=1e-5, rtol=1e-5)


def test_in_place_accumulation_keeps_gradients():
    """forward_parts accumulates into the gathered group term in place: values and every gradient equal the
    concatenated layer's."""
    torch.manual_seed(2)
    layer = LinNormAct(9, 12, "gelu")
    a = torch.randn(200, 4, requires_grad=True)
    b = torch.randn(200, 2, requires_grad=True)
    g = torch.randn(20, 3, requires_grad=True)
    ids = torch.randint(0, 20, (200,))
    out = layer.forward_parts([(g, ids), (a, None), (b, None)])
    grads = torch.autograd.grad(out.square().sum(), [a, b, g, layer[0].weight])
    ref = layer(torch.cat([g[ids], a, b], dim=1))
    ref_grads = torch.autograd.grad(ref.square().sum(), [a, b, g, layer[0].weight])
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


def test_model_runs_under_autocast(small_frames):
    """The in-place accumulations take the autocast compute dtype (in-place ops are not autocast): a training
    step and inference of the full recipe run under CPU bf16 autocast, the stand-in for CUDA fp16 AMP here."""
    from dataclasses import replace

    from fsd_helpers import TINY, batch_of, permissive

    from fsd.config import CPU
    from fsd.model.fsd import FSD

    cfg = replace(TINY, head=CPU.head, correction=replace(TINY.correction, direction=True, train_mode="nms"))
    cfg = replace(cfg, voxel=replace(cfg.voxel, norm="bn"), encoder=replace(cfg.encoder, grouping="flat"))
    torch.manual_seed(0)
    model = FSD(cfg).train()
    batch, targets = batch_of(small_frames[:2], cfg, step=10_000)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch, targets)
    assert out.losses and all(torch.isfinite(v) for v in out.losses.values())
    sum(out.losses.values()).backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []
    model = FSD(permissive(cfg)).eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        dets = model(batch)
    assert dets.boxes.dtype == torch.float32 and len(dets.boxes) > 0


@pytest.mark.parametrize("norm", ["bn", "ln"])
def test_voxel_encoder_pools_before_the_last_relu_at_inference(norm):
    """Inference pools the last layer's pre-activations and applies ReLU per voxel: equal to the training
    order (activation per point, then the max)."""
    from fsd.model.voxel_encoder import DynamicVoxelEncoder

    torch.manual_seed(4)
    enc = DynamicVoxelEncoder(4, (8, 16, 16), norm=norm).eval()
    if norm == "bn":  # non-trivial running statistics, so the folded affine layer is not the identity
        with torch.no_grad():
            for layer in enc.layers:
                bn = layer[1]
                bn.running_mean.uniform_(-1, 1)
                bn.running_var.uniform_(0.5, 2.0)
                bn.weight.uniform_(0.5, 1.5)
                bn.bias.uniform_(-0.5, 0.5)
    n, v = 600, 50
    points = torch.randn(n, 4) * 3
    p2v = torch.randint(0, v, (n,))
    p2v[:v] = torch.arange(v)
    centers = torch.randn(v, 3)
    with torch.no_grad():
        fast = enc(points, p2v, centers, v)
    plain = enc(points, p2v, centers, v)  # autograd on: activation per point, then the max
    torch.testing.assert_close(fast, plain.detach(), atol=1e-5, rtol=1e-5)
    assert (fast == 0).any() and (fast > 0).any()  # the ReLU is active on some channels


def test_feature_precision_never_switches_off_an_outer_autocast():
    """Training under a trainer's AMP keeps autocast on inside the feature stages (a disabled autocast region
    would silently run them in fp32); inference with precision bf16 turns it on; fp32 leaves it off."""
    from dataclasses import replace

    from fsd_helpers import TINY

    from fsd.model.fsd import FSD

    x = torch.zeros(2, 3)
    model = FSD(replace(TINY, test=replace(TINY.test, precision="bf16"))).train()
    with torch.autocast("cpu", dtype=torch.bfloat16), model._feature_amp(x):
        assert torch.is_autocast_enabled("cpu")
    model.eval()
    with torch.no_grad(), model._feature_amp(x):
        assert torch.is_autocast_enabled("cpu")
    model.cfg = replace(model.cfg, test=replace(model.cfg.test, precision="fp32"))
    with torch.no_grad(), model._feature_amp(x):
        assert not torch.is_autocast_enabled("cpu")


def test_chunked_segment_max_of_product_equals_the_full_product():
    """The voxel encoder's last layer pools chunks of x @ w: the same maxima as pooling the whole product,
    in the product's dtype, with 0 for an empty segment."""
    from fsd.model.voxel_encoder import _segment_max_of_product
    from fsd.ops.segment import segment_max

    torch.manual_seed(0)
    x, w_t = torch.randn(1000, 8), torch.randn(8, 6)
    ids = torch.randint(0, 50, (1000,))
    ids[ids == 7] = 8  # segment 7 is empty
    want = segment_max(x @ w_t, ids, 51)
    got = _segment_max_of_product(x, w_t, ids, 51, chunk=128)  # 8 chunks
    assert torch.equal(got, want)
    assert torch.all(got[7] == 0) and torch.all(got[50] == 0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert _segment_max_of_product(x, w_t, ids, 51, chunk=128).dtype == (x @ w_t).dtype
