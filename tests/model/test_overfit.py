"""A tiny FSD overfits one simulated frame on the CPU: the loss falls >= 10x and the boxes are found.

The default run overfits a crop of the frame holding two well-seen cars (200 steps, about 10 s of CPU);
`make test-slow` runs the whole frame, every class (360 steps, about 45 s).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from fsd_helpers import TINY, batch_of

from fsd.config import FSDConfig
from fsd.model.fsd import FSD
from fsd.ops.boxes import iou_3d
from fsd.structures import Frame


def overfit_config(warmup_steps: int) -> FSDConfig:
    """TINY with the foreground warm-up and buffer over the first warmup_steps, final threshold 0.2."""
    return replace(
        TINY,
        grouping=replace(TINY.grouping, warmup_steps=warmup_steps, buffer_steps=warmup_steps),
        test=replace(TINY.test, score_thresh=0.2),
    )


def overfit(frame, cfg: FSDConfig, steps: int, lr: float, seed: int = 0):
    torch.manual_seed(seed)
    model = FSD(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    history = []
    for step in range(steps):
        batch, targets = batch_of([frame], cfg, step=step)
        model.train()
        loss = sum(model(batch, targets).losses.values())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
    first = sum(history[:5]) / 5
    last = sum(history[-10:]) / 10
    model.eval()
    with torch.no_grad():
        out = model(batch_of([frame], cfg)[0])
    return model, first, last, out, targets


def crop(frame: Frame, lo: tuple[float, float], hi: tuple[float, float]) -> Frame:
    """The points and boxes of frame whose x, y lie in [lo, hi] (metres)."""
    lo_, hi_ = np.asarray(lo), np.asarray(hi)
    pm = ((frame.points[:, :2] >= lo_) & (frame.points[:, :2] <= hi_)).all(axis=1)
    bm = ((frame.boxes[:, :2] >= lo_) & (frame.boxes[:, :2] <= hi_)).all(axis=1)
    num = None if frame.num_points is None else frame.num_points[bm]
    return Frame(frame.points[pm], frame.boxes[bm], frame.labels[bm], num_points=num)


def test_tiny_model_overfits_two_cars(small_frames):
    frame = crop(small_frames[0], (-6.0, -26.0), (10.0, -8.0))  # about 900 points, cars of 131 and 223
    assert frame.num_points is not None and (frame.num_points >= 100).sum() == 2
    _single_threaded(_check_overfit, frame, overfit_config(warmup_steps=33), steps=200)


@pytest.mark.slow
def test_tiny_model_overfits_one_frame(small_frames):
    _single_threaded(_check_overfit, small_frames[0], overfit_config(warmup_steps=60), steps=360)


def _single_threaded(fn, *args, **kwargs):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic kernels; the small ops gain nothing from a second thread
    try:
        fn(*args, **kwargs)
    finally:
        torch.set_num_threads(threads)


def _check_overfit(frame: Frame, cfg: FSDConfig, steps: int) -> None:
    t0 = time.process_time()
    _, first, last, out, targets = overfit(frame, cfg, steps=steps, lr=8e-3)
    cpu_s = time.process_time() - t0
    assert last < first / 10, f"loss fell from {first:.3f} to {last:.3f} only"
    assert len(out.boxes) > 0
    iou = iou_3d(targets.boxes, out.boxes)  # [M, D]
    same_class = targets.labels[:, None] == out.labels[None, :]
    best = torch.where(same_class, iou, torch.zeros_like(iou)).max(dim=1).values  # [M] best same-class IoU
    assert frame.num_points is not None
    well_seen = torch.as_tensor(frame.num_points[frame.num_points >= 5] >= 100)  # same order as targets
    assert bool((best[well_seen] >= 0.5).all()), f"same-class IoUs with the ground truth {best.tolist()}"
    assert float(best.median()) >= 0.5, f"same-class IoUs with the ground truth {best.tolist()}"
    print(f"overfit: loss {first:.3f} -> {last:.3f}, IoUs {best.tolist()}, cpu {cpu_s:.0f} s")
