"""The console scripts exist and print usage."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


@pytest.mark.parametrize("script", ["fsd", "fsd-service"])
def test_console_script_prints_usage(script: str) -> None:
    exe = BIN / script
    if not exe.exists():
        pytest.skip(f"{script} not installed in this environment")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()


def test_version_has_one_source():
    import importlib.metadata

    import fsd
    from fsd.detector import load_detector

    assert importlib.metadata.version("fsd-service") == fsd.__version__
    assert load_detector("tiny").version == fsd.__version__
