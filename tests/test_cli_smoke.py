"""The console scripts exist, print usage, and `fsd detect` turns a point-cloud file into valid JSON."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fsd.cli import main as fsd_main
from fsd.config import PRESETS
from fsd.sim import SimConfig, simulate_frame
from fsd.structures import Frame

BIN = Path(sys.executable).parent
SENSOR_HEIGHT_M = 1.73  # the saved cloud is in a KITTI-like sensor frame: ground at z = -1.73 m

SMALL_SIM = replace(
    SimConfig.training(),
    scene_range_m=30.0,
    max_range_m=40.0,
    num_cars=(4, 4),
    num_pedestrians=(2, 2),
    max_rays=20_000,
)


@pytest.mark.parametrize("script", ["fsd", "fsd-service"])
def test_console_script_prints_usage(script: str) -> None:
    exe = BIN / script
    if not exe.exists():
        pytest.skip(f"{script} not installed in this environment")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()


@pytest.mark.parametrize("script", ["fsd", "fsd-service"])
def test_version_flag_prints_the_version(script: str) -> None:
    import fsd

    exe = BIN / script
    if not exe.exists():
        pytest.skip(f"{script} not installed in this environment")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=120)
    assert (out.returncode, out.stdout, out.stderr) == (0, f"{script} {fsd.__version__}\n", "")


def _parsers(script: str) -> dict[str, argparse.ArgumentParser]:
    """Every (sub)command's parser of a CLI by its prog ("fsd", "fsd detect", "fsd bench latency", ...)."""
    if script == "fsd":
        from fsd.cli import build_bench_range_parser as bench_range_parser
        from fsd.cli import build_parser
    else:
        from service.cli import build_parser
    found: dict[str, argparse.ArgumentParser] = {}
    todo = [build_parser()]
    while todo:
        parser = todo.pop()
        found[parser.prog] = parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += [p for p in action.choices.values() if p.add_help]  # `bench range` parses on its own
    if script == "fsd":
        found["fsd bench range"] = bench_range_parser()
    return found


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, str]:
    """name -> help of each subcommand of a parser."""
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: str(a.help) for a in action._choices_actions}


@pytest.mark.parametrize("argv", [["fsd"], ["fsd-service"], ["fsd", "bench"]])
def test_bare_command_lists_its_subcommands_and_what_each_does(argv: list[str]) -> None:
    exe = BIN / argv[0]
    if not exe.exists():
        pytest.skip(f"{argv[0]} not installed in this environment")
    out = subprocess.run([str(exe), *argv[1:]], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    text = " ".join(out.stderr.split())  # argparse wraps long help lines
    subs = _subcommands(_parsers(argv[0])[" ".join(argv)])
    assert len(subs) >= 2
    for name, help_text in subs.items():
        assert f"{name} {' '.join(help_text.split())}" in text, (name, out.stderr)


@pytest.mark.parametrize("script", ["fsd", "fsd-service"])
def test_checkpoint_device_and_score_thresh_options_say_what_they_take(script: str) -> None:
    seen = set()
    for prog, parser in _parsers(script).items():
        for action in parser._actions:
            for flag in {"--checkpoint", "--device", "--score-thresh"} & set(action.option_strings):
                seen.add(flag)
                assert action.help and len(action.help) > 20, (prog, flag, action.help)
                assert "default" in action.help, (prog, flag, action.help)
                if flag == "--device":
                    assert "cpu" in action.help and "cuda" in action.help, (prog, action.help)
    assert seen == {"--checkpoint", "--device", "--score-thresh"}


def test_version_has_one_source():
    import importlib.metadata

    import fsd
    from fsd.detector import load_detector

    assert importlib.metadata.version("fsd-service") == fsd.__version__
    assert load_detector("tiny").version == fsd.__version__


@pytest.fixture(scope="module")
def cloud(tmp_path_factory) -> tuple[Path, Frame]:
    """A small simulated sweep saved as .npy [N, 4] in a sensor frame 1.73 m above the ground."""
    frame = simulate_frame(11, SMALL_SIM)
    pts = np.asarray(frame.points[:, :4], dtype=np.float32).copy()
    pts[:, 2] -= SENSOR_HEIGHT_M
    path = tmp_path_factory.mktemp("cloud") / "sweep.npy"
    np.save(path, pts)
    return path, frame


def _check_json(doc: dict, path: Path, class_names: tuple[str, ...], score_thresh: float) -> None:
    assert doc["input"] == str(path) and isinstance(doc["model"], str)
    mount = doc["mount"]  # .npy carries no mounting: fsd detect estimated it from the ground
    assert mount["status"] == "ok", mount["reason"]
    assert mount["height_m"] == pytest.approx(SENSOR_HEIGHT_M, abs=0.05)
    assert abs(mount["roll_deg"]) < 2 and abs(mount["pitch_deg"]) < 2
    for det in doc["detections"]:
        assert set(det) == {"label", "score", "x", "y", "z", "l", "w", "h", "yaw"}
        assert det["label"] in class_names and score_thresh <= det["score"] <= 1
        assert all(math.isfinite(det[k]) for k in ("x", "y", "z", "l", "w", "h", "yaw"))
        assert min(det["l"], det["w"], det["h"]) > 0 and -math.pi <= det["yaw"] <= math.pi


def test_fsd_detect_script_writes_valid_json(cloud) -> None:
    exe = BIN / "fsd"
    if not exe.exists():
        pytest.skip("fsd not installed in this environment")
    path, _ = cloud
    cmd = [str(exe), "detect", "--input", str(path), "--checkpoint", "tiny", "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    _check_json(json.loads(out.stdout), path, PRESETS["tiny"].class_names, 0.0)


def test_fsd_detect_finds_the_cars_in_the_files_frame(cloud) -> None:
    """The shipped cpu weights through the CLI: cars found where they are, in the file's own frame."""
    path, frame = cloud
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = fsd_main(
            ["detect", "--input", str(path), "--checkpoint", "cpu", "--score-thresh", "0.3", "--json"]
        )
    assert rc == 0
    doc = json.loads(buf.getvalue())
    class_names = PRESETS["cpu"].class_names
    _check_json(doc, path, class_names, 0.3)
    car = class_names.index("car")
    assert frame.num_points is not None
    seen = frame.boxes[(frame.labels == car) & (frame.num_points >= 100)]  # [C, 7] canonical frame
    assert len(seen) >= 2
    cars = np.array([[d["x"], d["y"], d["z"]] for d in doc["detections"] if d["label"] == "car"])
    found = 0
    for box in seen:
        dist = np.hypot(cars[:, 0] - box[0], cars[:, 1] - box[1]) if len(cars) else np.array([np.inf])
        i = int(dist.argmin())
        if dist[i] < 1.0:
            found += 1
            assert cars[i, 2] == pytest.approx(box[2] - SENSOR_HEIGHT_M, abs=0.3)  # back in the file's frame
    # how many is the shipped weights' business (tests/test_shipped_metrics.py); here: some, in the right place
    assert found >= 1, f"found none of {len(seen)} well-observed cars"
