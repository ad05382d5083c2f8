"""Training loop: AdamW, one-cycle cosine LR, gradient clipping, foreground warm-up, AMP on CUDA,
periodic checkpoints with exact resume, CSV (+ TensorBoard when installed) logs, DDP via torchrun.

Data order is a pure function of (seed, step): frame index and augmentation seed are derived from the
step, so a resumed run sees exactly the batches an uninterrupted run would.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import cast

import numpy as np
import torch
from torch import nn

from fsd.config import PRESETS, FSDConfig
from fsd.detector import save_checkpoint
from fsd.model.fsd import FSD
from fsd.model.types import PointBatch, Targets
from fsd.structures import Frame


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (official: AdamW, wd 0.05, clip 10, cyclic cosine LR)."""

    steps: int = 1000
    batch_size: int = 2
    lr: float = 2e-3  # peak of the one-cycle schedule
    weight_decay: float = 0.05
    grad_clip: float = 10.0
    pct_start: float = 0.1  # share of steps spent ramping up
    ckpt_every: int = 200
    log_every: int = 10
    seed: int = 0
    num_frames: int = 2000  # size of the training pool (frames are reused across epochs)
    augment: bool = True
    amp: bool = True  # only used on CUDA
    min_box_points: int = 5  # ignore ground-truth boxes with fewer points
    init: str | None = (
        None  # start from this checkpoint's weights (a fine-tune: fresh optimiser and schedule)
    )
    step_offset: int = 0  # the foreground warm-up/buffer schedule counts from this step (a fine-tune's start)
    # train only the parameters under this module path (e.g. "correction.flip"); the rest is frozen and runs in
    # eval mode (BatchNorm statistics kept); with init, only modules under it may be missing from the checkpoint
    train_only: str | None = None
    # with init: load only the weights under these comma-separated module paths (e.g. "vfe,encoder,seg_head");
    # every other weight starts fresh (the Table 5 ablation's shared stage 1)
    init_modules: str | None = None
    # also write step_NNNNNN.pt (weights only, loadable by fsd eval) at every checkpoint
    keep_checkpoints: bool = False
    # with cfg.loss.consistency > 0: every second sample is the one before it moved by U(-pair_shift, pair_shift)
    # metres in x and in y (boxes with it), for the shift-consistency loss (LossConfig.consistency)
    pair_shift: float = 0.2
    extra: dict = field(default_factory=dict)


def shift_pair(
    frame: Frame, rng: np.random.Generator, max_shift: float, pc_range: Sequence[float]
) -> tuple[Frame, Frame]:
    """(frame without the points within max_shift of the x/y range border, that cloud moved: shifted_copy).

    Both halves of the pair then keep the same points, in the same order, inside the model's range."""
    xy = np.asarray(frame.points)[:, :2]
    lo = np.asarray(pc_range[:2], np.float32) + max_shift
    hi = np.asarray(pc_range[3:5], np.float32) - max_shift
    inner = replace(frame, points=np.asarray(frame.points)[((xy >= lo) & (xy < hi)).all(axis=1)])
    return inner, shifted_copy(inner, rng, max_shift)


def shifted_copy(frame: Frame, rng: np.random.Generator, max_shift: float) -> Frame:
    """frame moved by U(-max_shift, max_shift) metres in x and in y, its boxes with it (a shift-consistency pair)."""
    d = rng.uniform(-max_shift, max_shift, size=2).astype(np.float32)
    points = np.array(frame.points, np.float32, copy=True)
    points[:, :2] += d
    boxes = np.array(frame.boxes, np.float32, copy=True).reshape(-1, 7)
    boxes[:, :2] += d
    return replace(frame, points=points, boxes=boxes)


def frames_to_batch(
    frames: Sequence[Frame], cfg: FSDConfig, device, step: int, min_points: int, pairs: bool = False
):
    """Collate frames into (PointBatch, Targets) on device (pairs: Targets.pairs, see shifted_copy)."""
    pts, idx, boxes, labels, bb = [], [], [], [], []
    for i, f in enumerate(frames):
        p = np.asarray(f.points, np.float32)
        if p.shape[1] < cfg.in_channels:
            p = np.pad(p, ((0, 0), (0, cfg.in_channels - p.shape[1])))
        pts.append(p[:, : cfg.in_channels])
        idx.append(np.full(len(p), i, np.int64))
        keep = f.labels >= 0
        if f.num_points is not None:
            keep &= f.num_points >= min_points
        boxes.append(np.asarray(f.boxes, np.float32)[keep])
        labels.append(np.asarray(f.labels, np.int64)[keep])
        bb.append(np.full(int(keep.sum()), i, np.int64))
    t = lambda a: torch.from_numpy(np.concatenate(a)).to(device)  # noqa: E731
    batch = PointBatch(t(pts), t(idx), len(frames))
    targets = Targets(t(boxes).reshape(-1, 7), t(labels), t(bb), step=step, pairs=pairs)
    return batch, targets


def _prefixes(paths: str | None) -> tuple[str, ...]:
    """Comma-separated module paths ("sir,box_head") as a tuple; None or empty: ()."""
    return tuple(p.strip() for p in (paths or "").split(",") if p.strip())


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    """name is one of the module paths, or lies under one of them."""
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def load_init(model: nn.Module, state: dict, train_only: str | None, init_modules: str | None = None) -> None:
    """Load a fine-tune's starting weights: strict, except that modules under train_only may be new.

    With init_modules, only the checkpoint's weights under those module paths are loaded (each of them must
    match the model), and every other weight of the model keeps its fresh initialisation."""
    keep = _prefixes(init_modules)
    if keep:
        state = {k: v for k, v in state.items() if _under(k, keep)}
        if not state:
            raise ValueError(f"--init checkpoint has no weights under {init_modules!r}")
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches raise even when not strict
        raise ValueError(f"--init checkpoint does not match the model: {err}") from err
    # a weight may be missing from the checkpoint if it is trained anew, or was never asked for
    trained, loaded = _prefixes(train_only), keep
    bad = [k for k in missing if not _under(k, trained) and (not loaded or _under(k, loaded))]
    if bad or unexpected:
        raise ValueError(
            f"--init checkpoint does not match the model: missing {bad}, unexpected {list(unexpected)}"
        )


def freeze_except(model: nn.Module, prefix: str) -> None:
    """requires_grad only for parameters under the module path(s) prefix (comma-separated); raises if there
    are none."""
    paths = _prefixes(prefix)
    trainable = 0
    for name, p in model.named_parameters():
        p.requires_grad_(_under(name, paths))
        trainable += int(p.requires_grad)
    if trainable == 0:
        raise ValueError(f"train_only={prefix!r} names no parameter of the model")


def set_frozen_eval(model: nn.Module, prefix: str) -> None:
    """Eval mode (no dropout, BatchNorm statistics kept) for every submodule outside the module path(s) prefix
    (comma-separated); the root stays in training mode, so the forward still takes the training paths (targets,
    proposals, losses)."""
    paths = _prefixes(prefix)
    for name, module in model.named_modules():
        if name and not _under(name, paths):
            module.eval()
    for name, module in model.named_modules():
        if name and _under(name, paths):
            module.train()


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """No weight decay on norms and biases."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or "norm" in name else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


class ProgressBar:
    """A one-line progress bar on stderr with each loss term."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.t0 = total, enabled, time.time()

    def update(self, step: int, losses: dict[str, float]) -> None:
        if not self.enabled:
            return
        done = step / max(1, self.total)
        bar = "#" * int(30 * done) + "-" * (30 - int(30 * done))
        rate = (time.time() - self.t0) / max(1, step)
        terms = " ".join(f"{k.removeprefix('loss_')}={v:.3f}" for k, v in losses.items())
        sys.stderr.write(f"\r[{bar}] {step}/{self.total} {rate:.2f}s/it {terms}   ")
        sys.stderr.flush()


def train(
    preset: str | FSDConfig,
    frame_source: Callable[[int, np.random.Generator], Frame],
    out_dir: str | Path,
    tcfg: TrainConfig = TrainConfig(),
    device: str = "cpu",
    resume: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    preset_name: str | None = None,
    model_factory: Callable[[FSDConfig], nn.Module] | None = None,
) -> Path:
    """Train FSD; frame_source(index, rng) gives an (augmented) training frame. Returns the last checkpoint.

    stop_after ends the run early at that step (checkpointing it), for tests of exact resume.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = PRESETS[preset] if isinstance(preset, str) else preset
    preset_name = preset_name or (preset if isinstance(preset, str) else "custom")
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if distributed:
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        if device.startswith("cuda"):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(device)
    torch.manual_seed(tcfg.seed)
    model = (model_factory or FSD)(cfg).to(device)
    if tcfg.init:
        init = torch.load(tcfg.init, map_location=device, weights_only=False)
        load_init(model, init["model"], tcfg.train_only, tcfg.init_modules)
    if tcfg.train_only:
        freeze_except(model, tcfg.train_only)
    opt = torch.optim.AdamW(param_groups(model, tcfg.weight_decay), lr=tcfg.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt,
        max_lr=tcfg.lr,
        total_steps=tcfg.steps,
        pct_start=tcfg.pct_start,
        anneal_strategy="cos",
        div_factor=25.0,
        final_div_factor=1e3,
    )
    use_amp = tcfg.amp and device.startswith("cuda")
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    start = 0
    last = out / "last.pt"
    if resume and last.exists():
        ckpt = torch.load(last, map_location=device, weights_only=False)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        torch.set_rng_state(ckpt["rng_cpu"])
        if torch.cuda.is_available() and ckpt.get("rng_cuda") is not None:
            torch.cuda.set_rng_state_all(ckpt["rng_cuda"])
        start = ckpt["step"]
    net = model
    if distributed:
        net = nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    if rank == 0:
        (out / "train_config.json").write_text(
            json.dumps({"preset": preset_name, "train": asdict(tcfg), "device": device}, indent=2)
        )
    log_path = out / "log.csv"
    writer = _tensorboard(out) if rank == 0 else None
    bar = ProgressBar(tcfg.steps, progress and rank == 0)
    net.train()
    if tcfg.train_only:
        set_frozen_eval(model, tcfg.train_only)
    pairs = getattr(getattr(cfg, "loss", None), "consistency", 0.0) > 0
    if pairs and tcfg.batch_size % 2:
        raise ValueError(
            f"the shift-consistency loss trains on pairs: batch_size {tcfg.batch_size} must be even"
        )
    per_rank = tcfg.batch_size // 2 if pairs else tcfg.batch_size  # source frames per rank and step
    t_start = time.time()
    step = start
    for step in range(start + 1, tcfg.steps + 1):
        frames: list[Frame] = []
        for j in range(tcfg.batch_size):
            rng = np.random.default_rng([tcfg.seed, step, rank, j])
            if pairs and j % 2:  # the second of a pair: the sample before it, moved
                frames[-1], moved = shift_pair(frames[-1], rng, tcfg.pair_shift, cfg.voxel.pc_range)
                frames.append(moved)
                continue
            slot = (step - 1) * per_rank * world + rank * per_rank + (j // 2 if pairs else j)
            frames.append(frame_source(slot % tcfg.num_frames, rng))
        batch, targets = frames_to_batch(
            frames, cfg, device, step + tcfg.step_offset, tcfg.min_box_points, pairs=pairs
        )
        with torch.autocast("cuda", dtype=torch.float16, enabled=use_amp):
            output = net(batch, targets)
        loss = cast(torch.Tensor, sum(output.losses.values()))
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.unscale_(opt)
        grad_norm = float(nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip))
        scaler.step(opt)
        scaler.update()
        sched.step()
        terms = {k: float(v.detach()) for k, v in output.losses.items()}
        if rank == 0:
            bar.update(step, terms)
            if step % tcfg.log_every == 0 or step == tcfg.steps:
                row = {
                    "step": step,
                    "loss": float(loss.detach()),
                    **terms,
                    "lr": sched.get_last_lr()[0],
                    "grad_norm": grad_norm,
                    **{k: v for k, v in output.stats.items()},
                    "elapsed_s": time.time() - t_start,
                }
                _append_csv(log_path, row)
                if writer is not None:
                    for k, v in row.items():
                        writer.add_scalar(k, v, step)
            if step % tcfg.ckpt_every == 0 or step == tcfg.steps or step == stop_after:
                _save_state(last, model, opt, sched, scaler, step, preset_name, tcfg)
                if tcfg.keep_checkpoints:  # a loadable snapshot per checkpoint, to choose on validation
                    save_checkpoint(
                        out / f"step_{step:06d}.pt", model, preset_name, _weights_extra(step, tcfg)
                    )
        if stop_after is not None and step >= stop_after:
            break
    if rank == 0:
        sys.stderr.write("\n") if progress else None
        if step >= tcfg.steps:
            save_checkpoint(out / "model.pt", model, preset_name, _weights_extra(step, tcfg))
    if distributed:
        torch.distributed.destroy_process_group()
    return out / "model.pt" if step >= tcfg.steps else last


def _weights_extra(step: int, tcfg: TrainConfig) -> dict:
    """What a weights-only checkpoint (model.pt, step_NNNNNN.pt) records besides the model."""
    return {"step": step, "total_steps": step + tcfg.step_offset, "train": asdict(tcfg)}


def _save_state(path: Path, model, opt, sched, scaler, step: int, preset: str, tcfg: TrainConfig) -> None:
    from fsd.detector import model_payload

    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            **model_payload(model),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "scaler": scaler.state_dict(),
            "step": step,
            "rng_cpu": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "preset": preset,
            "train": asdict(tcfg),
        },
        tmp,
    )
    os.replace(tmp, path)


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tb"))
