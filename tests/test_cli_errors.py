"""User mistakes get one line and exit status 2 in both CLIs; bugs keep their traceback (issue 26, point 6).

Each case runs the real command (`fsd.cli.main` / `service.cli.main`, real readers, checkpoints, settings)
on a real mistake: a missing or unreadable file, a bad option value. The message must be ONE line on
stderr, ``fsd <subcommand>: ...`` (``fsd-service <subcommand>: ...``), naming what is wrong, with nothing
on stdout. The console scripts themselves are checked once each as subprocesses (no traceback).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fsd.cli import main as fsd_main
from service.cli import main as service_main

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    import torch

    d = tmp_path_factory.mktemp("mistakes")
    out = {
        "cloud": d / "cloud.npy",
        "garbage": d / "garbage.npy",
        "short": d / "short.bin",
        "notes": d / "notes.txt",
        "state": d / "state.pt",
    }
    np.save(out["cloud"], np.random.default_rng(0).uniform(-20, 20, (300, 4)).astype(np.float32))
    out["garbage"].write_bytes(b"not numpy at all")
    out["short"].write_bytes(b"\0" * 6)  # not a whole number of float32 rows
    out["notes"].write_text("# just some notes\n")
    torch.save({"weights": torch.zeros(2)}, out["state"])  # a torch file, not an fsd checkpoint
    return out


def _fill(argv: list[str], names: dict[str, Path]) -> list[str]:
    """argv with each ``{name}`` replaced by that fixture path."""
    for key, value in names.items():
        argv = [a.replace("{" + key + "}", str(value)) for a in argv]
    return argv


def _one_line(capsys, rc: int, prefix: str, needle: str) -> str:
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    assert cap.out == "", cap.out
    assert cap.err.startswith(prefix + ": ") and cap.err.count("\n") == 1, cap.err
    assert needle in cap.err and "Traceback" not in cap.err, cap.err
    return cap.err


FSD_CASES = [
    # (argv with {name} for the fixture files, prefix, needle)
    (["detect", "--input", "nosuchfile.bin"], "fsd detect", "no such file or folder: nosuchfile.bin"),
    (["detect", "--input", "{garbage}"], "fsd detect", "garbage.npy"),
    (["detect", "--input", "{short}"], "fsd detect", "do not split into rows"),
    (["detect", "--input", "{notes}"], "fsd detect", "cannot tell the point format"),
    (["detect", "--input", "{cloud}", "--format", "xyz"], "fsd detect", "unknown point format 'xyz'"),
    (
        ["detect", "--input", "{cloud}", "--checkpoint", "nope.pt"],
        "fsd detect",
        "checkpoint nope.pt not found",
    ),
    (
        ["detect", "--input", "{cloud}", "--checkpoint", "{notes}"],
        "fsd detect",
        "not a torch checkpoint file",
    ),
    (["detect", "--input", "{cloud}", "--checkpoint", "{state}"], "fsd detect", "not an fsd checkpoint"),
    (["detect", "--input", "{cloud}", "--score-thresh", "car:high"], "fsd detect", "'high' is not a number"),
    (["detect", "--input", "{cloud}", "--score-thresh", "van:0.3"], "fsd detect", "'van': no such class"),
    (
        ["detect", "--input", "{cloud}", "--device", "gpu0"],
        "fsd detect",
        "--device 'gpu0' is not a torch device",
    ),
    (["detect", "--input", "{cloud}", "--extent", "-5"], "fsd detect", "--extent must be > 0"),
    (["detect", "--input", "{cloud}", "--extent", "wide"], "fsd detect", "invalid float value: 'wide'"),
    (["detect"], "fsd detect", "the following arguments are required: --input"),
    (["eval", "--data", "kitti:/nonexistent/kitti"], "fsd eval", "/nonexistent/kitti does not exist"),
    (["eval", "--data", "waymo"], "fsd eval", "--data waymo"),
    (["eval", "--data", "sim:testing"], "fsd eval", "--data sim:testing"),
    (["eval", "--checkpoint", "{notes}", "--data", "sim:test", "--frames", "1"], "fsd eval", "notes.txt"),
    (["train", "--preset", "huge", "--out", "{tmp}"], "fsd train", "--preset 'huge': no such preset"),
    (["train", "--init", "{garbage}", "--out", "{tmp}"], "fsd train", "not a torch checkpoint file"),
    (["train", "--steps", "many", "--out", "{tmp}"], "fsd train", "invalid int value: 'many'"),
    (
        ["train", "--preset", "tiny", "--consistency", "1", "--batch-size", "3", "--out", "{tmp}"],
        "fsd train",
        "--batch-size 3 must be even",
    ),
    (["train", "--preset", "tiny", "--consistency", "-1", "--out", "{tmp}"], "fsd train", "must be >= 0"),
    (
        ["train", "--preset", "tiny", "--variant", "dense", "--consistency", "1", "--out", "{tmp}"],
        "fsd train",
        "the shift-consistency loss is FSD's",
    ),
    (
        ["train", "--sim", "mixed", "--pair-shift", "0", "--out", "{tmp}"],
        "fsd train",
        "--pair-shift 0.0: must be > 0",
    ),
    (["bench", "latency", "--input", "{garbage}"], "fsd bench latency", "garbage.npy"),
    (["bench", "range", "--ranges", "far", "--json", "{tmp}/r.json"], "fsd bench range", "'far'"),
    (["frobnicate"], "fsd", "invalid choice: 'frobnicate'"),
]


@pytest.mark.parametrize(
    ("argv", "prefix", "needle"), FSD_CASES, ids=[" ".join(c[0])[:50] for c in FSD_CASES]
)
def test_fsd_user_mistakes_are_one_line_and_status_2(files, tmp_path, capsys, argv, prefix, needle) -> None:
    argv = _fill(argv, {**files, "tmp": tmp_path})
    capsys.readouterr()
    try:
        rc = fsd_main(argv)
    except SystemExit as exc:  # argparse's own errors exit from parse_args
        rc = exc.code  # type: ignore[assignment]
    _one_line(capsys, rc, prefix, needle)


SERVICE_CASES = [
    (["publish", "--source", "files", "--files", "nosuch.bin"], "fsd-service publish", "nosuch.bin"),
    (["publish", "--source", "files", "--files", "{garbage}"], "fsd-service publish", "garbage.npy"),
    (["run", "--device", "tpu"], "fsd-service run", "device 'tpu'"),
    (["run", "--max-batch", "0", "--device", "tpu"], "fsd-service run", "max_batch"),  # two errors, one line
    (["run", "--sensors", "[{"], "fsd-service run", "--sensors is not valid JSON"),
    (["run", "--max-batch", "four"], "fsd-service run", "invalid int value: 'four'"),
    (["demo", "--checkpoint", "/nonexistent/model.pt"], "fsd-service demo", "/nonexistent/model.pt"),
    (["health", "--zenoh-config", "/nonexistent/z.json5"], "fsd-service health", "/nonexistent/z.json5"),
]


@pytest.mark.parametrize(
    ("argv", "prefix", "needle"), SERVICE_CASES, ids=[" ".join(c[0])[:50] for c in SERVICE_CASES]
)
def test_service_user_mistakes_are_one_line_and_status_2(
    files, capsys, monkeypatch, argv, prefix, needle
) -> None:
    for name in ("FSD_ZENOH_CONFIG", "ZENOH_CONFIG", "FSD_CHECKPOINT", "FSD_DEVICE"):
        monkeypatch.delenv(name, raising=False)
    argv = _fill(argv, files)
    capsys.readouterr()
    try:
        rc = service_main(argv)
    except SystemExit as exc:
        rc = exc.code  # type: ignore[assignment]
    _one_line(capsys, rc, prefix, needle)


@pytest.mark.parametrize("bug", [ValueError("a bug"), KeyError("a bug"), RuntimeError("a bug")])
def test_programming_errors_still_raise(files, monkeypatch, bug) -> None:
    """Only user mistakes are reported in one line: an error from the code itself keeps its traceback."""

    def broken(args, emit):
        raise bug

    monkeypatch.setattr("fsd.tasks.detect_files", broken)
    with pytest.raises(type(bug), match="a bug"):
        fsd_main(["detect", "--input", str(files["cloud"])])


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["fsd", "detect", "--input", "nosuchfile.bin"], "fsd detect: no such file or folder: nosuchfile.bin\n"),
        (["fsd-service", "publish", "--source", "files", "--files", "nosuch.bin"],
         "fsd-service publish: no such point file: nosuch.bin\n"),
    ],
)  # fmt: skip
def test_console_scripts_print_one_line_without_a_traceback(tmp_path, argv, line) -> None:
    exe = BIN / argv[0]
    if not exe.exists():
        pytest.skip(f"{argv[0]} not installed in this environment")
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(
        [str(exe), *argv[1:]], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert (res.returncode, res.stdout, res.stderr) == (2, "", line)
