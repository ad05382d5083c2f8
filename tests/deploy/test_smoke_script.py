"""deploy/smoke.sh: valid bash, and on a machine where no container engine runs it names the failing step."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "smoke.sh"


def test_smoke_script_is_valid_bash_and_executable():
    assert os.access(SCRIPT, os.X_OK)
    res = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_smoke_script_without_an_engine_fails_at_the_engine_step(tmp_path):
    # a PATH with the shell's basic tools but no docker and no podman
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("dirname", "grep", "sleep", "cat"):
        found = shutil.which(tool)
        if found:
            (bin_dir / tool).symlink_to(found)
    env = {"PATH": str(bin_dir), "HOME": str(tmp_path)}
    res = subprocess.run(
        [shutil.which("bash") or "/bin/bash", str(SCRIPT)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 1
    assert "FAILED at step 'engine'" in res.stderr and "neither docker nor podman" in res.stderr
    assert "step 'build'" not in res.stdout
