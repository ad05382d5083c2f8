"""`fsd bench range` end to end on a small cloud: peak memory of both models at each range, then their latency."""

from __future__ import annotations

import json
import math

import numpy as np

from fsd.cli import bench_range_main as main


def test_bench_range_times_both_models_and_measures_their_memory(tmp_path):
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-20, -20, -0.2, 0], [20, 20, 2.0, 1], size=(6000, 4)).astype(np.float32)
    src = tmp_path / "cloud.npy"
    np.save(src, cloud)
    out = tmp_path / "range.json"
    code = main(
        [
            "--input",
            str(src),
            "--ranges",
            "8,16",
            "--runs",
            "1",
            "--warmup",
            "0",
            "--fsd",
            "tiny",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    rows = report["results"]
    assert [(r["model"], r["range_m"]) for r in rows] == [
        ("fsd", 8.0),
        ("dense", 8.0),
        ("fsd", 16.0),
        ("dense", 16.0),
    ]
    for r in rows:
        assert r["median_ms"] > 0 and len(r["times_ms"]) == 1
        assert math.isfinite(r["peak_mem_mb"]) and r["peak_mem_mb"] >= 0
    assert rows[2]["points"] > rows[0]["points"]  # the 16 m crop holds more of the cloud
    assert "pinned" in report["memory_method"] or "ru_maxrss" in report["memory_method"]
