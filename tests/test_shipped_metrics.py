"""`fsd eval` on the shipped checkpoint reproduces the committed metrics (docs/metrics/*.json).

The smoke file (8 test frames) runs in the default suite; the full 100-frame table is a slow test.
CPU kernels are not bitwise reproducible across thread counts, so APs may move by a hair: tolerance 0.005.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsd.tasks import run_eval

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "fsd" / "weights" / "cpu.pt"


def _check(path: Path) -> None:
    committed = json.loads(path.read_text())
    assert committed["checkpoint"] == "fsd/weights/cpu.pt"
    # the committed file says which precision produced it ("auto" resolves per machine: bf16 with AMX)
    result, _ = run_eval(
        str(WEIGHTS), committed["data"], committed["num_frames"], precision=committed.get("precision", "fp32")
    )
    assert result["num_frames"] == committed["num_frames"]
    for name, cls in committed["classes"].items():
        got = result["classes"][name]
        assert got["num_gt"] == cls["num_gt"], name
        for kind in ("ap_3d", "ap_bev"):
            for thr, value in cls[kind].items():
                assert got[kind][thr] == pytest.approx(value, abs=0.005), (name, kind, thr)
        assert got["ap_center"] == pytest.approx(cls["ap_center"], abs=0.005), name
    for bucket, value in committed["length_breakdown"].items():
        assert result["length_breakdown"][bucket] == pytest.approx(value, abs=0.005), bucket


def test_shipped_weights_reproduce_smoke_metrics():
    _check(ROOT / "docs" / "metrics" / "fsd_sim_test_smoke.json")


@pytest.mark.slow
def test_shipped_weights_reproduce_committed_table():
    _check(ROOT / "docs" / "metrics" / "fsd_sim_test.json")
