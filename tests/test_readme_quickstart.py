"""The README's first commands, verbatim, in a fresh clone without ../shared (issue 26).

The set-up commands (`make demo`, `make test`) are what is running this suite, so the clone borrows this
interpreter's environment as its `.venv`; every other line of the README's model-CLI block is either run
verbatim or listed below as long-running or needing the user's own data, so a new line must be classified.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUN = ("fsd sample", "fsd detect --input sample.bin")
LONG = ("fsd train", "fsd eval", "fsd bench")  # minutes to hours: run by other tests and by reproduce.sh
USER_DATA = ("velodyne/",)  # needs a KITTI scan the user brings


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def _commands(block: str) -> list[str]:
    out = []
    for line in block.splitlines():
        cmd = re.split(r"\s{2,}#", line)[0].strip()
        if cmd:
            out.append(cmd)
    return out


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and a git checkout")
    dest = tmp_path_factory.mktemp("fresh") / "repo"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(dest)], check=True, timeout=120)
    (dest / ".venv").symlink_to(Path(sys.prefix))
    assert not (dest.parent / "shared").exists()
    return dest


def _bash(clone: Path, script: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FSD_", "VIRTUAL_ENV"))}
    env.update(HOME=str(clone.parent), OMP_NUM_THREADS="1")
    return subprocess.run(
        ["bash", "-e", "-c", "source .venv/bin/activate\n" + script],
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_readme_model_cli_block_runs_verbatim_in_a_fresh_clone(clone):
    readme = (clone / "README.md").read_text()
    assert "source .venv/bin/activate" in readme
    block = next(b for b in _blocks(readme, "bash") if "fsd sample --out sample.bin" in b)
    cmds = _commands(block)
    run = [c for c in cmds if c.startswith(RUN)]
    unclassified = [
        c for c in cmds if c not in run and not c.startswith(LONG) and not any(u in c for u in USER_DATA)
    ]
    assert not unclassified, f"README lines the quickstart test neither runs nor skips: {unclassified}"
    assert [c.split()[1] for c in run] == ["sample", "detect"]
    res = _bash(clone, "\n".join(run + ["fsd --version", "fsd-service --version"]))
    assert res.returncode == 0, res.stdout + res.stderr
    assert (clone / "sample.bin").stat().st_size > 100_000 and (clone / "bev.png").stat().st_size > 10_000
    # fsd detect says which score it reports from, and lists boxes
    assert "score >=" in res.stdout + res.stderr, res.stdout
    assert re.search(r"\b(car|pedestrian|cyclist)\b", res.stdout), res.stdout

    # the library example, verbatim, on the sample the CLI block wrote
    (py,) = [b for b in _blocks(readme, "python") if "fsd.load_detector" in b and "sample.bin" in b]
    (clone / "readme_example.py").write_text(py + "\nprint(len(det_in_file_frame.boxes))\n")
    res = _bash(clone, "python readme_example.py")
    assert res.returncode == 0, res.stdout + res.stderr
    assert int(res.stdout.split()[-1]) > 0
