"""FSD on CUDA gives the CPU's detections (skipped without a GPU)."""

from __future__ import annotations

import pytest
import torch
from fsd_helpers import TINY, batch_of, permissive

from fsd.model.fsd import FSD

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_full_model_cuda_matches_cpu(small_frames):
    cfg = permissive(TINY)
    torch.manual_seed(0)
    model = FSD(cfg).eval()
    batch, _ = batch_of(small_frames[:2], cfg)
    with torch.no_grad():
        cpu = model(batch)
        gpu_batch = type(batch)(batch.points.cuda(), batch.batch_idx.cuda(), batch.batch_size)
        gpu = model.cuda()(gpu_batch)
    assert len(gpu.boxes) == len(cpu.boxes)
    order_c, order_g = torch.argsort(cpu.scores), torch.argsort(gpu.scores.cpu())
    torch.testing.assert_close(gpu.boxes.cpu()[order_g], cpu.boxes[order_c], atol=1e-3, rtol=1e-3)


def test_training_step_on_cuda(small_frames):
    model = FSD(TINY).cuda().train()
    batch, targets = batch_of(small_frames[:2], TINY)
    to = lambda t: t.cuda()  # noqa: E731
    batch = type(batch)(to(batch.points), to(batch.batch_idx), batch.batch_size)
    targets = type(targets)(to(targets.boxes), to(targets.labels), to(targets.box_batch), targets.step)
    out = model(batch, targets)
    sum(out.losses.values()).backward()
    assert all(p.grad is not None for p in model.parameters())
