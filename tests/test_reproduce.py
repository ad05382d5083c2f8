"""benchmarks/reproduce.sh is a recipe from scratch (issue 28): its dry run prints every command, each one parses
with the real program's own parser, and every checkpoint it reads is shipped or made by an earlier step."""

from __future__ import annotations

import argparse
import os
import re
import runpy
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from fsd.cli import build_bench_range_parser, build_parser
from fsd.config import PRESETS

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "reproduce.sh"
REAL = "/data/real labelled"  # never read by a dry run; a space checks the quoting


def _dry_run(**env: str) -> list[list[str]]:
    """The dry run's commands (each split as the shell would), side studies included."""
    res = subprocess.run(
        ["bash", str(SCRIPT), "--dry-run"],
        cwd=ROOT,
        env={**os.environ, "FSD_REAL_DATA": REAL, "STUDIES": "1", **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines and all(line.startswith("+ ") for line in lines), res.stdout
    return [shlex.split(line[2:]) for line in lines]


def _program(argv: list[str]) -> tuple[dict[str, str], list[str]]:
    """(the variables of a leading `env VAR=value ...`, the program's argv)."""
    env = {}
    if argv[0] == "env":
        argv = argv[1:]
        while re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", argv[0]):
            name, _, value = argv[0].partition("=")
            env[name] = value
            argv = argv[1:]
    return env, argv


@pytest.fixture(scope="module")
def programs() -> list[tuple[dict[str, str], list[str]]]:
    return [_program(c) for c in _dry_run()]


@pytest.fixture(scope="module")
def commands(programs) -> list[list[str]]:
    return [argv for _, argv in programs]


def test_the_script_is_strict_and_replays_no_history() -> None:
    text = SCRIPT.read_text()
    assert "set -euo pipefail" in text
    assert "git show" not in text and "git checkout" not in text
    assert not re.search(r"python\S*\s+-c\b", text), "no inline python edits of checkpoints"
    assert "../shared" not in text


def test_a_dry_run_runs_nothing_and_needs_the_real_data_folder(tmp_path) -> None:
    res = subprocess.run(
        ["bash", str(SCRIPT), "--dry-run"],
        cwd=ROOT,
        env={k: v for k, v in os.environ.items() if k != "FSD_REAL_DATA"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "FSD_REAL_DATA" in res.stderr and not res.stdout
    runs = tmp_path / "runs"
    assert _dry_run(RUNS=str(runs), DRY_RUN="1") and not runs.exists()


def test_every_fsd_command_parses(commands) -> None:
    fsd = [c for c in commands if c[0].endswith("/fsd")]
    assert {c[1] for c in fsd} == {"train", "eval", "bench"}
    for argv in fsd:
        if argv[1:3] == ["bench", "range"]:
            build_bench_range_parser().parse_args(argv[3:])
        else:
            args = build_parser().parse_args(argv[1:])
            if args.command == "train":
                assert args.out.startswith("runs/"), argv
                if "+" in args.data:  # the real split comes from FSD_REAL_DATA
                    assert args.data == f"sim+av1-train:{REAL}/argoverse1", argv


class _Parsed(Exception):
    pass


def test_every_benchmark_command_parses(commands, monkeypatch) -> None:
    """Each `python benchmarks/X.py ...` line through X's own argparse parser: the script runs as __main__ up to
    its parse_args, which parses the line for real (an unknown flag exits 2) and then stops the script."""
    real_parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise _Parsed(real_parse(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    monkeypatch.setattr(sys, "path", list(sys.path))
    scripts = set()
    for argv in (c for c in commands if c[0].endswith("/python")):
        script = ROOT / argv[1]
        assert script.parent == ROOT / "benchmarks" and script.is_file(), argv
        scripts.add(script.name)
        monkeypatch.setattr(sys, "argv", [str(script), *argv[2:]])
        with pytest.raises(_Parsed):
            runpy.run_path(str(script), run_name="__main__")
    assert {"choose_checkpoint.py", "tune_real.py", "real_frames.py", "tune_inference.py"} <= scripts


def test_only_known_programs_run(commands) -> None:
    for argv in commands:
        name = Path(argv[0]).name
        assert name in {"fsd", "python", "bash", "cp", "mkdir"}, argv
        if name == "bash":
            assert (ROOT / argv[1]).is_file() and argv[1].startswith("benchmarks/"), argv


def test_every_checkpoint_read_is_made_by_an_earlier_step(programs) -> None:
    """From scratch: no step reads a checkpoint that an earlier one did not make, the shipped files included.
    Reads: --init, --checkpoint and --fsd (comma lists), the ablation's STAGE1, cp's source. Made: each training
    run's model.pt and, with --keep-checkpoints, its step_*.pt (a dry run's chosen checkpoint is the placeholder
    step_CHOSEN.pt of its run), --write files, cp's destination."""
    made_files: set[str] = set()
    kept_runs: set[str] = set()
    for env, argv in programs:
        if argv[0] == "cp":
            reads, writes = [argv[1]], [argv[2]]
        else:
            opts = dict(zip(argv, [*argv[1:], ""], strict=True))
            reads = [
                p for key in ("--init", "--checkpoint", "--fsd") for p in opts.get(key, "").split(",") if p
            ]
            reads += [env["STAGE1"]] if "STAGE1" in env else []
            writes = [opts["--write"]] if "--write" in opts else []
            if len(argv) > 1 and argv[1] == "train":
                writes.append(f"{opts['--out']}/model.pt")
                if "--keep-checkpoints" in argv:
                    kept_runs.add(opts["--out"])
        for path in reads:
            ok = (
                path in PRESETS
                or path in made_files
                or (Path(path).parent.as_posix() in kept_runs and Path(path).name.startswith("step_"))
            )
            assert ok, f"{' '.join(argv[:3])} reads {path}, which no earlier step makes"
        made_files.update(writes)
    assert {"fsd/weights/cpu.pt", "benchmarks/weights/dense_cpu.pt"} <= made_files
