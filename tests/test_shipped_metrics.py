"""`fsd eval` on the shipped checkpoint reproduces the committed metrics (docs/metrics/*.json).

Pinned metrics are produced and checked in fp32, so they hold on every x86 CPU: benchmarks/isa_spread.py
measured the 8 smoke frames identical (max difference 0.0000) on the AMX box with its own AVX512 kernels,
with ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 and with default/SSE41, each at 1 and 2 threads
(docs/BENCHMARKS.md). The tolerance of 0.005 leaves room for kernel reorderings of other torch builds.

bf16 is checked for equivalence with fp32, not against committed numbers, on the classes with at least 20
boxes in the 8 frames (car, pedestrian, cyclist): there bf16 moved the shipped weights' APs by at most 0.015
where it is native (AMX), 0.010 under the AVX2 kernels and 0.014 under the default ones (both emulated), so
BF16_TOLERANCE is 0.04. Trucks (12 boxes), buses (6) and the vehicle-length buckets are left out: one box more
or less moves them by 0.08-0.09.

The smoke file (8 test frames) runs in the default suite; the full table is a slow test.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsd.data.real_data import real_data_root
from fsd.tasks import run_eval

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "fsd" / "weights" / "cpu.pt"
SMOKE = ROOT / "docs" / "metrics" / "fsd_sim_test_smoke.json"
TOLERANCE = 0.005
BF16_TOLERANCE = 0.04


def _aps(result: dict) -> dict[str, float]:
    out = {}
    for name, cls in result["classes"].items():
        for kind in ("ap_3d", "ap_bev"):
            for thr, value in cls[kind].items():
                if value is not None:
                    out[f"{name} {kind}@{thr}"] = value
        if cls["ap_center"] is not None:
            out[f"{name} ap_center"] = cls["ap_center"]
    for bucket, value in result["length_breakdown"].items():
        if value is not None:
            out[f"length {bucket}"] = value
    return out


def _check(path: Path) -> None:
    committed = json.loads(path.read_text())
    assert committed["checkpoint"] == "fsd/weights/cpu.pt"
    assert committed["precision"] == "fp32", "pinned metrics must be fp32 (bf16 rounds differently per ISA)"
    result, _ = run_eval(str(WEIGHTS), committed["data"], committed["num_frames"], precision="fp32")
    assert result["num_frames"] == committed["num_frames"]
    assert result["precision"] == "fp32"
    for name, cls in committed["classes"].items():
        assert result["classes"][name]["num_gt"] == cls["num_gt"], name
    got, want = _aps(result), _aps(committed)
    assert got.keys() == want.keys()
    for key, value in want.items():
        assert got[key] == pytest.approx(value, abs=TOLERANCE), key


def test_shipped_weights_reproduce_smoke_metrics():
    _check(SMOKE)


def test_bf16_inference_matches_fp32_within_tolerance():
    committed = json.loads(SMOKE.read_text())
    result, _ = run_eval(str(WEIGHTS), committed["data"], committed["num_frames"], precision="bf16")
    assert result["precision"] == "bf16"
    got, want = _aps(result), _aps(committed)
    big = {name for name, cls in committed["classes"].items() if cls["num_gt"] >= 20}
    want = {k: v for k, v in want.items() if k.split()[0] in big}
    assert {k.split()[0] for k in want} == {"car", "pedestrian", "cyclist"}
    worst = max(want, key=lambda k: abs(got[k] - want[k]))
    assert abs(got[worst] - want[worst]) <= BF16_TOLERANCE, (worst, got[worst], want[worst])


def test_metrics_json_records_the_machine():
    committed = json.loads(SMOKE.read_text())
    machine = committed["machine"]
    for key in ("cpu_model", "cpu_capability", "threads", "torch", "precision"):
        assert machine[key], key


@pytest.mark.slow
def test_shipped_weights_reproduce_committed_table():
    _check(ROOT / "docs" / "metrics" / "fsd_sim_test.json")


REAL = real_data_root() / "argoverse1"  # $FSD_REAL_DATA, which tests/conftest.py defaults


@pytest.mark.skipif(not REAL.is_dir(), reason="the real Argoverse 1 log is not beside the repository")
def test_shipped_weights_on_real_validation_sweeps():
    """The shipped weights were chosen on av1-val (docs/TRAINING.md); on its first 4 sweeps (fp32) they gave
    vehicle 0.941, pedestrian 0.713, 1.5 false positives per frame at their reporting score 0.4."""
    import torch

    ckpt = torch.load(WEIGHTS, map_location="cpu", weights_only=False)
    assert ckpt["inference_tuned"]["real"]["split"].startswith("av1-val:")
    result, _ = run_eval(str(WEIGHTS), f"av1-val:{REAL}", 4, precision="fp32", stability=False)
    real = result["real"]
    assert real["score_thresh"] == ckpt["config"]["test"]["report_thresh"] == 0.4
    assert real["groups"]["vehicle"]["ap"] == pytest.approx(0.941, abs=0.01)
    assert real["groups"]["pedestrian"]["ap"] == pytest.approx(0.713, abs=0.01)
    assert real["fp_per_frame"] <= 2.0
