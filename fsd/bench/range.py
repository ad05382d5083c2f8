"""Range-scaling benchmark (FSD paper Fig. 5 and Table 4): FSD vs the dense BEV counterpart vs perception range.

Both models run in ONE process on the SAME clouds, cropped to |x|, |y| <= R for each range R. The dense
model's grid is set to +-R (it covers the whole perception range, so its cost follows the area); FSD keeps
its preset's range (its cost follows the points, not the range). For each (input, sparsity, range, model):
median and p90 latency over `runs` timed forwards after `warmup` untimed ones (the two models alternate, so
background load hits both alike), the peak memory of one forward (measured before any timing), and the
points / non-empty voxels the model saw.

Peak memory is measured the same way for both models. CPU: peak RSS above the RSS just before the forward:
the kernel's high-water mark is reset through /proc/self/clear_refs and read from VmHWM, and glibc's mmap
threshold is pinned at 64 KiB (mallopt) so freed tensors go back to the OS at once instead of being kept in
the heap (tracemalloc does not see torch's allocations). The pin holds only for the memory pass, which runs
first: pinned, each large allocation is a fresh mmap, page-faulted on first touch, which slows both models (FSD,
with many mid-size tensors, most), so the timed runs use glibc's warmed-up thresholds (32 MiB mmap, 64 MiB trim). CUDA: torch.cuda.max_memory_allocated minus the
allocation before the forward.

Inputs: --input FILE, else the first Argoverse 2 sweep of the real-data folder when there is one ($FSD_REAL_DATA;
docs/ARCHITECTURE.md, "Real data"), and simulated 200 m scenes (SimConfig.benchmark()). Sparsity (paper Table 4):
`none`; `noground`: points with z < 0.2 m in the canonical frame removed; `corridor` (simulated scenes only): only
points with |y| < 10 m (a road ROI).

FSD with random weights (no shipped `cpu` weights) would find no foreground and skip grouping, SIR and group
correction; for a fair cost its thresholds are then opened (every point is a foreground candidate) so every
stage runs at the preset's caps: max_fg_per_class points per class, max_groups groups, max_proposals
proposals. The dense model is random-initialised with its score threshold opened the same way (top_k peaks
reach NMS). The JSON says which.

The program (`fsd bench range`: its options, the JSON and PNG it writes) is ``fsd.cli.bench_range_main``.
"""

from __future__ import annotations

import ctypes
import gc
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fsd.config import FSDConfig
from fsd.data.real_data import read_first_av2_sweep
from fsd.model.dense import DENSE_PRESETS, DenseDetector, with_range
from fsd.model.types import PointBatch
from fsd.ops.hardware import cpu_capability, cpu_model

SPARSITIES = ("none", "noground", "corridor")
GROUND_Z = 0.2  # m, canonical frame: points below are "ground" for the noground variant
CORRIDOR_Y = 10.0  # m, |y| half-width of the road corridor


@dataclass(frozen=True)
class BenchInput:
    """One benchmark cloud in the canonical frame: points [N, 4] float32; kind "real" or "sim"."""

    name: str
    kind: str
    points: np.ndarray


# ------------------------------------------------------------------------------------------------------
def load_inputs(
    path: str | None, fmt: str | None, sim_seeds: list[int], real: bool = True
) -> list[BenchInput]:
    """The real cloud (--input, else the first AV2 sweep under $FSD_REAL_DATA, if any) and simulated scenes."""
    out = []
    if not real:
        pass
    elif path is not None:
        from fsd.data.readers import read_frame

        frame = read_frame(path, fmt)
        out.append(BenchInput(str(path), "real", np.asarray(frame.points, np.float32)[:, :4]))
    elif (frame := read_first_av2_sweep()) is not None:
        out.append(BenchInput(frame.name, "real", np.asarray(frame.points, np.float32)[:, :4]))
    if sim_seeds:
        from fsd.sim import SimConfig, simulate_frame

        for seed in sim_seeds:
            frame = simulate_frame(seed, SimConfig.benchmark())
            out.append(
                BenchInput(f"sim:benchmark/seed{seed}", "sim", np.asarray(frame.points, np.float32)[:, :4])
            )
    return out


def apply_sparsity(points: np.ndarray, sparsity: str) -> np.ndarray:
    """The cloud with ground removed (noground) or cut to the road corridor (corridor)."""
    if sparsity == "noground":
        return points[points[:, 2] >= GROUND_Z]
    if sparsity == "corridor":
        return points[np.abs(points[:, 1]) < CORRIDOR_Y]
    return points


def crop(points: np.ndarray, range_m: float) -> np.ndarray:
    """Points with |x| <= R and |y| <= R."""
    return points[(np.abs(points[:, 0]) <= range_m) & (np.abs(points[:, 1]) <= range_m)]


# ------------------------------------------------------------------------------------------------------
def _pin_malloc() -> bool:
    """Fix glibc's mmap threshold at 64 KiB so freed tensors return to the OS (RSS tracks live memory)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(-3, 64 * 1024))  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        return False


def _unpin_malloc() -> None:
    """Undo _pin_malloc with the values glibc's dynamic thresholds settle at once a program has freed large
    blocks (mmap threshold 32 MiB, trim threshold twice that); an explicit mallopt turns the dynamic rule off."""
    libc = ctypes.CDLL("libc.so.6")
    libc.mallopt(-3, 32 * 1024 * 1024)  # M_MMAP_THRESHOLD
    libc.mallopt(-1, 64 * 1024 * 1024)  # M_TRIM_THRESHOLD


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


class PeakMemory:
    """Peak memory of one call, MB above the level just before it (CPU: RSS high-water; CUDA: allocated)."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.method = (
            "cuda max_memory_allocated" if self.cuda else "peak RSS delta (VmHWM reset via clear_refs)"
        )
        if not self.cuda:
            try:
                Path("/proc/self/clear_refs").write_text("5")
            except OSError:
                self.method = "peak RSS delta (ru_maxrss, not resettable: upper range only)"

    def measure(self, fn) -> float:
        gc.collect()
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            fn()
            torch.cuda.synchronize()
            return (torch.cuda.max_memory_allocated() - base) / 2**20
        if "clear_refs" in self.method:
            Path("/proc/self/clear_refs").write_text("5")
            base = _status_kb("VmRSS")
            fn()
            return (_status_kb("VmHWM") - base) / 1024
        import resource

        base = _status_kb("VmRSS")
        fn()
        return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024


def _open_thresholds(cfg: FSDConfig, fg_cap: int | None = None) -> FSDConfig:
    """Every point a foreground candidate and every proposal kept, so each stage runs at its caps.

    Random scores pick the same points for every class, so the per-class cap is split over the classes
    (default: max_fg_per_class / K, i.e. one class's cap in total, about what a trained model keeps on a
    car-dominated 200 m sweep: the AV2 fixture has 8.3k car points, capped at 4000). fg_cap overrides it.
    """
    k = cfg.num_classes
    cap = fg_cap if fg_cap is not None else cfg.grouping.max_fg_per_class // k
    return replace(
        cfg,
        grouping=replace(cfg.grouping, score_thresh=(0.0,) * k, max_fg_per_class=cap),
        test=replace(cfg.test, score_thresh=0.0),
    )


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_benchmark(inputs: list[BenchInput], ranges: list[float], sparsities: list[str], args) -> dict:
    """Latency / memory rows for both models over inputs x sparsity x ranges."""
    t_start = time.time()
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)

    import warnings

    from fsd.detector import load_model

    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        fsd_model, fsd_preset, fsd_source = load_model(args.fsd, str(device))
    fsd_model.eval()
    forced = fsd_source == "random-init"
    if forced:
        fsd_model.cfg = _open_thresholds(fsd_model.cfg, args.fsd_fg_cap)
    dense_cfg = DENSE_PRESETS[args.dense_preset]
    base_cfg = fsd_model.cfg
    torch.manual_seed(0)
    dense_base = DenseDetector(with_range(base_cfg, max(ranges)), dense_cfg).to(device).eval()
    dense_state = dense_base.state_dict()

    cases = []  # (input, sparsity, range, batch)
    for inp in inputs:
        for sparsity in sparsities:
            if sparsity == "corridor" and inp.kind != "sim":
                continue
            cloud = apply_sparsity(inp.points, sparsity)
            for r in sorted(ranges):
                pts = crop(cloud, r)
                batch = PointBatch(
                    torch.from_numpy(np.ascontiguousarray(pts)).to(device),
                    torch.zeros(len(pts), dtype=torch.long, device=device),
                    1,
                    profile=True,  # per-stage wall times; on CPU this adds no synchronisation
                )
                cases.append((inp, sparsity, r, batch))

    def models_at(r: float) -> dict:
        dense = DenseDetector(with_range(base_cfg, r), dense_cfg).to(device).eval()
        dense.load_state_dict(dense_state)
        return {"fsd": fsd_model, "dense": dense}

    # 1. peak memory of one forward per case (after one untimed one), glibc's mmap threshold pinned at 64 KiB
    pinned = _pin_malloc() if device.type == "cpu" else False
    mem = PeakMemory(device)
    peaks = []
    for _, _, r, batch in cases:
        with torch.inference_mode():
            for model in models_at(r).values():
                model(batch)
                peaks.append(mem.measure(lambda model=model, batch=batch: model(batch)))
    # 2. latency, with the allocator back at glibc's warmed-up defaults: pinned, each large allocation is a
    #    fresh mmap, page-faulted on first touch, which slows both models (FSD, with many mid-size tensors, most)
    if pinned:
        _unpin_malloc()
    rows = []
    for inp, sparsity, r, batch in cases:
        rows.extend(_time_pair(models_at(r), batch, args.warmup, args.runs, device, inp, sparsity, r))
        print(
            f"  {inp.name} {sparsity:8s} R={r:5.0f} m  "
            + "  ".join(f"{x['model']} {x['median_ms']:8.1f} ms" for x in rows[-2:]),
            file=sys.stderr,
            flush=True,
        )
    for row, peak in zip(rows, peaks, strict=True):
        row["peak_mem_mb"] = peak
    return {
        "device": _device_name(device, args.threads),
        "input": ", ".join(f"{i.name} ({len(i.points)} points)" for i in inputs),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "runs": args.runs,
        "warmup": args.warmup,
        "memory_method": mem.method + ("; glibc mmap threshold pinned at 64 KiB" if pinned else ""),
        "fsd": {
            "preset": fsd_preset,
            "weights": fsd_source,
            "forced_foreground": forced,
            "max_fg_per_class": fsd_model.cfg.grouping.max_fg_per_class,
            "score_thresh": list(fsd_model.cfg.grouping.score_thresh),
            "max_groups": fsd_model.cfg.grouping.max_groups,
            "max_proposals": fsd_model.cfg.correction.max_proposals,
            "voxel_size": list(fsd_model.cfg.voxel.voxel_size),
            "pc_range": list(fsd_model.cfg.voxel.pc_range),
        },
        "dense": {
            "preset": args.dense_preset,
            "weights": "random-init",
            "score_thresh": base_cfg.test.score_thresh,
            "bev_cell": list(dense_base.bev_cell),
            "config": asdict(dense_cfg),
            "params": sum(p.numel() for p in dense_base.parameters()),
        },
        "results": rows,
        "wall_s": time.time() - t_start,
    }


def _time_pair(models: dict, batch: PointBatch, warmup: int, runs: int, device, inp, sparsity, r):
    """Warm up both models, then alternate timed runs (peak memory is measured separately)."""
    times: dict[str, list[float]] = {name: [] for name in models}
    stats = {}
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        for model in models.values():
            for _ in range(warmup):
                model(batch)
        for _ in range(runs):
            for name, model in models.items():
                out: dict[str, Any] = {}

                def fwd(model=model, out=out):
                    sync()
                    t0 = time.perf_counter()
                    out["o"] = model(batch)
                    sync()
                    out["ms"] = (time.perf_counter() - t0) * 1000

                fwd()
                times[name].append(out["ms"])
                stats[name] = out["o"].stats
                del out
    rows = []
    for name in models:
        s = stats[name]
        row = {
            "model": name,
            "input": inp.name,
            "sparsity": sparsity,
            "range_m": r,
            "median_ms": statistics.median(times[name]),
            "p90_ms": _percentile(times[name], 90),
            "peak_mem_mb": float("nan"),
            "points": int(s["points"]),
            "voxels": int(s["voxels"]),
            "times_ms": times[name],
            "stages_ms": {k.removeprefix("ms_"): round(v, 1) for k, v in s.items() if k.startswith("ms_")},
        }
        if name == "dense":
            row["bev_cells"] = int(s["bev_cells"])
        else:
            row.update(fg_points=int(s.get("fg_points", 0)), groups=int(s.get("groups", 0)))
            row["proposals"] = int(s.get("proposals", 0))
        rows.append(row)
    return rows


def _device_name(device: torch.device, threads: int) -> str:
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    cpu = f"{cpu_model()} ({cpu_capability()})"
    return f"cpu: {cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {threads} threads"


# ------------------------------------------------------------------------------------------------------
def format_table(report: dict) -> str:
    """Markdown table: one line per (input, sparsity, range) with both models side by side and the ratios."""
    by_key: dict[tuple, dict] = {}
    for row in report["results"]:
        by_key.setdefault((row["input"], row["sparsity"], row["range_m"]), {})[row["model"]] = row
    lines = [
        "| input | sparsity | range ±R (m) | points | voxels | FSD median / p90 ms | dense median / p90 ms "
        "| dense/FSD latency | FSD peak MB | dense peak MB | dense/FSD memory |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (inp, sp, r), pair in by_key.items():
        f, d = pair["fsd"], pair["dense"]
        lines.append(
            f"| {inp} | {sp} | {r:.0f} | {f['points']:,} | {f['voxels']:,} "
            f"| {f['median_ms']:.0f} / {f['p90_ms']:.0f} | {d['median_ms']:.0f} / {d['p90_ms']:.0f} "
            f"| {d['median_ms'] / f['median_ms']:.1f}x | {f['peak_mem_mb']:.0f} | {d['peak_mem_mb']:.0f} "
            f"| {d['peak_mem_mb'] / max(f['peak_mem_mb'], 1e-3):.1f}x |"
        )
    return "\n".join(lines)


def plot(report: dict, path: str | Path) -> None:
    """Latency and peak memory vs range for both models (paper Fig. 5); one line per input and sparsity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    series: dict[tuple, list] = {}
    for row in report["results"]:
        series.setdefault((row["model"], row["input"], row["sparsity"]), []).append(row)
    inputs = sorted({k[1] for k in series})
    markers = dict(zip(inputs, "osD^v", strict=False))
    styles = {"none": "-", "noground": "--", "corridor": ":"}
    colors = {"fsd": "tab:blue", "dense": "tab:red"}
    for (model, inp, sp), rows in series.items():
        rows = sorted(rows, key=lambda x: x["range_m"])
        rr = [x["range_m"] for x in rows]
        label = f"{'FSD' if model == 'fsd' else 'dense'} · {inp.split('/')[0]} · {sp}"
        kw = dict(color=colors[model], ls=styles[sp], marker=markers[inp], alpha=1.0 if sp == "none" else 0.6)
        axes[0].plot(rr, [x["median_ms"] for x in rows], label=label, **kw)
        axes[1].plot(rr, [x["peak_mem_mb"] for x in rows], label=label, **kw)
    axes[0].set_ylabel("median latency (ms)")
    axes[1].set_ylabel("peak memory of one forward (MB)")
    for ax in axes:
        ax.set_xlabel("perception range ±R (m)")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left")
    fig.suptitle(f"FSD vs dense BEV detector vs range — {report['device']}", fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
