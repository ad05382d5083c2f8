"""The real-data folder (fsd/data/real_data.py): FSD_REAL_DATA, an explicit option first, one clear line without
either; and no product file names a folder outside the repository (issue 28)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fsd.data.real_data import (
    REAL_DATA_ENV,
    first_av2_sweep,
    real_data_files,
    real_data_root,
    resolve_real_data,
)

ROOT = Path(__file__).resolve().parents[2]


def test_the_folder_comes_from_the_variable(monkeypatch, tmp_path):
    monkeypatch.delenv(REAL_DATA_ENV, raising=False)
    assert real_data_root() is None and real_data_files("kitti/training/velodyne/*.bin") == []
    assert first_av2_sweep() is None
    monkeypatch.setenv(REAL_DATA_ENV, "  ")
    assert real_data_root() is None
    monkeypatch.setenv(REAL_DATA_ENV, str(tmp_path))
    assert real_data_root() == tmp_path


def test_an_explicit_folder_wins_and_neither_names_both(monkeypatch, tmp_path):
    monkeypatch.setenv(REAL_DATA_ENV, str(tmp_path / "env"))
    assert resolve_real_data(tmp_path / "given", "--real-data") == tmp_path / "given"
    assert resolve_real_data(None, "--real-data") == tmp_path / "env"
    monkeypatch.delenv(REAL_DATA_ENV)
    with pytest.raises(SystemExit) as err:
        resolve_real_data(None, "--data")
    message = str(err.value.code)
    assert "\n" not in message and "--data" in message and REAL_DATA_ENV in message


def test_first_av2_sweep_is_the_first_log_then_the_first_time(monkeypatch, tmp_path):
    for log in ("b-log", "a-log"):
        lidar = tmp_path / "av2" / "sensor" / "val" / log / "sensors" / "lidar"
        lidar.mkdir(parents=True)
        for ts in (200, 100):
            (lidar / f"{ts}.feather").write_bytes(b"")
    monkeypatch.setenv(REAL_DATA_ENV, str(tmp_path))
    sweep = first_av2_sweep()
    assert sweep is not None and sweep.parts[-4:] == ("a-log", "sensors", "lidar", "100.feather")


@pytest.mark.parametrize("script", ["choose_checkpoint.py", "tune_real.py"])
def test_benchmarks_without_data_fail_with_one_line(script, tmp_path):
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}  # no FSD_REAL_DATA
    argv = ["--run", str(tmp_path)] if script == "choose_checkpoint.py" else ["--checkpoint", "tiny"]
    res = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *argv],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--data" in lines[0] and REAL_DATA_ENV in lines[0], res.stderr


def test_no_product_file_names_a_folder_beside_the_repository():
    """Only tests read the fixtures beside the clone; the product finds real data through FSD_REAL_DATA.
    Recorded measurements (docs/metrics) keep the paths they were run with."""
    files = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    hits = []
    for name in files:
        if name.startswith(("tests/", "docs/metrics/")) or name.endswith(".pt"):
            continue
        path = ROOT / name
        if path.is_file() and "../shared" in path.read_text(errors="replace"):
            hits.append(name)
    assert not hits, f"files outside tests/ that name ../shared: {hits}"
