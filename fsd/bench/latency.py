"""`fsd bench latency`: whole-model and per-stage latency of one detector on one cloud, plus peak memory."""

from __future__ import annotations

import resource
import time
from dataclasses import replace

import numpy as np
import torch

from fsd.data.real_data import read_first_av2_sweep
from fsd.ops.hardware import machine_info


def default_cloud() -> tuple[np.ndarray, str]:
    """The first AV2 sweep of the real-data folder ($FSD_REAL_DATA) when there is one, else a simulated 200 m
    frame."""
    frame = read_first_av2_sweep()
    if frame is not None:
        return frame.points, f"av2:{frame.name.split('/')[1]}"  # frame.name: av2/<log>/<timestamp>
    from fsd.sim import SimConfig, simulate_frame

    return simulate_frame(2_000_000, SimConfig.benchmark()).points, "sim:benchmark:2000000"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _precision_used(model, device: str) -> str:
    """The feature stages' precision as run ("fp32" or "bf16"; the dense model is always fp32)."""
    from fsd.model.fsd import resolved_precision

    test = getattr(model.cfg, "test", None)
    return resolved_precision(getattr(test, "precision", "fp32"), torch.device(device))


def run_latency(args) -> dict:
    """Median / p90 over `runs` timed forwards after `warmup` ones; per-stage times from the model."""
    from fsd.detector import load_model, make_batch

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.input:
        from fsd.tasks import read_input

        cloud, source = read_input(args.input, args.format).points, str(args.input)
    else:
        cloud, source = default_cloud()
    model, preset, weights = load_model(args.checkpoint or args.preset, args.device)
    model.eval()
    if getattr(args, "precision", None):
        from fsd.tasks import set_precision

        set_precision(model, args.precision)
    if getattr(args, "saturate", False):
        # every point is a foreground candidate: the per-frame caps bound the cost (worst case)
        k = model.cfg.num_classes
        model.cfg = replace(
            model.cfg,
            grouping=replace(model.cfg.grouping, score_thresh=(0.0,) * k),
            test=replace(model.cfg.test, score_thresh=0.0),
        )
    batch = make_batch([cloud], model.cfg.in_channels, args.device)
    batch = replace(batch, profile=True)
    rss_before = peak_rss_mb()
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    totals, stages, stats = [], [], {}
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            t0 = time.perf_counter()
            out = model(batch)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            dt = (time.perf_counter() - t0) * 1000
            if i >= args.warmup:
                totals.append(dt)
                stages.append({k[3:]: v for k, v in out.stats.items() if k.startswith("ms_")})
                stats = {k: v for k, v in out.stats.items() if not k.startswith("ms_")}
    profile = None
    if getattr(args, "profile", 0):
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        activities = [ProfilerActivity.CPU] + (
            [ProfilerActivity.CUDA] if args.device.startswith("cuda") else []
        )
        with torch.inference_mode(), torch_profile(activities=activities) as prof:
            for _ in range(3):
                model(batch)
        profile = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile)
    names = list(stages[0])
    median = {
        "total": float(np.median(totals)),
        **{n: float(np.median([s[n] for s in stages])) for n in names},
    }
    p90 = {
        "total": float(np.percentile(totals, 90)),
        **{n: float(np.percentile([s[n] for s in stages], 90)) for n in names},
    }
    if args.device.startswith("cuda"):
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = peak_rss_mb()
    return {
        "preset": preset,
        "saturated_caps": bool(getattr(args, "saturate", False)),
        "weights": weights,
        "device": args.device if not args.device.startswith("cuda") else torch.cuda.get_device_name(),
        "threads": torch.get_num_threads(),
        "precision": _precision_used(model, args.device),
        "input": source,
        "points": int(len(cloud)),
        "points_in_range": int(stats.get("points", 0)),
        "voxels": int(stats.get("voxels", 0)),
        "fg_points": int(stats.get("fg_points", 0)),
        "groups": int(stats.get("groups", 0)),
        "proposals": int(stats.get("proposals", 0)),
        "detections": int(len(out.boxes)),
        "runs": args.runs,
        "median_ms": {k: round(v, 2) for k, v in median.items()},
        "p90_ms": {k: round(v, 2) for k, v in p90.items()},
        "peak_mem_mb": round(peak, 1),
        "peak_mem_note": "CPU: process peak RSS (includes the loaded input and Python); CUDA: max allocated",
        "rss_before_mb": round(rss_before, 1),
        "machine": machine_info(_precision_used(model, args.device)),
        **({"profile_3_forwards": profile} if profile is not None else {}),
    }
