"""A tiny FSD overfits one simulated frame on the CPU: the loss falls >= 10x and the boxes are found."""

from __future__ import annotations

import time
from dataclasses import replace

import torch
from fsd_helpers import TINY, batch_of

from fsd.model.fsd import FSD
from fsd.ops.boxes import iou_3d

OVERFIT = replace(
    TINY,
    grouping=replace(TINY.grouping, warmup_steps=60, buffer_steps=60),
    test=replace(TINY.test, score_thresh=0.2),
)


def overfit(frame, steps: int, lr: float, seed: int = 0):
    torch.manual_seed(seed)
    model = FSD(OVERFIT)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    first = last = None
    history = []
    for step in range(steps):
        batch, targets = batch_of([frame], OVERFIT, step=step)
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
        out = model(batch_of([frame], OVERFIT)[0])
    return model, first, last, out, targets


def test_tiny_model_overfits_one_frame(small_frames):
    frame = small_frames[0]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic kernels; the small ops gain nothing from a second thread
    try:
        _check_overfit(frame)
    finally:
        torch.set_num_threads(threads)


def _check_overfit(frame):
    t0 = time.process_time()
    _, first, last, out, targets = overfit(frame, steps=360, lr=8e-3)
    cpu_s = time.process_time() - t0
    assert last < first / 10, f"loss fell from {first:.3f} to {last:.3f} only"
    assert len(out.boxes) > 0
    iou = iou_3d(targets.boxes, out.boxes)  # [M, D]
    same_class = targets.labels[:, None] == out.labels[None, :]
    best = torch.where(same_class, iou, torch.zeros_like(iou)).max(dim=1).values  # [M] best same-class IoU
    well_seen = torch.as_tensor(frame.num_points[frame.num_points >= 5] >= 100)  # same order as targets
    assert bool((best[well_seen] >= 0.5).all()), f"same-class IoUs with the ground truth {best.tolist()}"
    assert float(best.median()) >= 0.5, f"same-class IoUs with the ground truth {best.tolist()}"
    print(f"overfit: loss {first:.3f} -> {last:.3f}, IoUs {best.tolist()}, cpu {cpu_s:.0f} s")
