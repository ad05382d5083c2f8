"""`fsd detect` over folders and globs (JSON Lines, --json-dir, --png folder, --extent), per-class score
thresholds on the final detections, and a quiet stop when stdout closes early (| head).

A stub detector stands in for the model (fixed boxes, known scores) so these run in well under a second;
the real model through the same code is tests/test_cli_smoke.py and tests/data/test_calibrate_detect.py.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fsd.cli import EXIT_BROKEN_PIPE
from fsd.cli import main as fsd_main
from fsd.structures import CLASS_NAMES

ROOT = Path(__file__).resolve().parents[1]
# car 0.5, car 0.35, pedestrian 0.35, cyclist 0.1 at 10-40 m
BOXES = np.array(
    [[10, 0, 1, 4, 2, 1.5, 0], [20, 5, 1, 4, 2, 1.5, 0], [30, -5, 1, 1, 1, 2, 0], [40, 0, 1, 2, 1, 2, 0]]
)
STUB = f"""
import numpy as np
import fsd.detector
from fsd.structures import Detections


class Stub:
    class_names = {CLASS_NAMES!r}
    source = "stub"

    def __init__(self, delay_s=0.0):
        self.delay_s = delay_s

    def predict(self, clouds):
        import time

        time.sleep(self.delay_s)
        boxes = np.array({BOXES.tolist()!r}, np.float32)
        return [Detections(boxes, np.array([0.5, 0.35, 0.35, 0.1], np.float32), np.array([0, 0, 3, 4]))]
"""


@pytest.fixture
def stub(monkeypatch):
    namespace: dict = {}
    exec(STUB, namespace)  # noqa: S102 - the stub above, shared with the subprocess test
    monkeypatch.setattr("fsd.detector.load_detector", lambda *a, **k: namespace["Stub"]())


@pytest.fixture
def scans(tmp_path) -> Path:
    folder = tmp_path / "scans"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in ("b.npy", "a.npy", "c.npy"):
        np.save(folder / name, rng.uniform(-50, 50, (500, 4)).astype(np.float32))
    (folder / "notes.txt").write_text("not a cloud")
    return folder


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = fsd_main(argv)
    return rc, buf.getvalue()


def _user_mistake(capsys, argv: list[str], needle: str) -> None:
    """argv is a user mistake: exit status 2, nothing on stdout, ONE line `fsd detect: ...` naming it."""
    capsys.readouterr()
    rc, out = _run(argv)
    err = capsys.readouterr().err
    assert (rc, out) == (2, ""), err
    assert err.startswith("fsd detect: ") and err.count("\n") == 1 and needle in err, err


def test_folder_gives_json_lines_in_order_with_per_class_thresholds(stub, scans, tmp_path):
    rc, out = _run(["detect", "--input", str(scans), "--json", "--no-calibrate", "--json-dir",
                    str(tmp_path / "js"), "--score-thresh", "car:0.4,pedestrian:0.3"])  # fmt: skip
    assert rc == 0
    docs = [json.loads(line) for line in out.splitlines()]
    assert [Path(d["input"]).name for d in docs] == ["a.npy", "b.npy", "c.npy"]  # sorted; notes.txt skipped
    for d in docs:  # the 0.35 car is below car:0.4; the cyclist has the default 0
        got = [(r["label"], r["score"]) for r in d["detections"]]
        assert got == [("car", 0.5), ("pedestrian", 0.35), ("cyclist", 0.1)]
    written = sorted(p.name for p in (tmp_path / "js").iterdir())
    assert written == ["a.json", "b.json", "c.json"]
    assert json.loads((tmp_path / "js" / "a.json").read_text()) == docs[0]


@pytest.mark.parametrize(
    ("thresh", "labels"),
    [("0.3", ["car", "car", "pedestrian"]), ("0.6,0,0,0.3,0.05", ["pedestrian", "cyclist"]), ("0", None)],
)
def test_glob_and_threshold_forms(stub, scans, thresh, labels):
    rc, out = _run(["detect", "--input", str(scans / "a*.npy"), "--json", "--no-calibrate",
                    "--score-thresh", thresh])  # fmt: skip
    (line,) = out.splitlines()  # a glob is a many-file run even when it matches one file: JSON Lines
    got = [r["label"] for r in json.loads(line)["detections"]]
    assert got == (labels or ["car", "car", "pedestrian", "cyclist"])


def test_one_file_keeps_the_indented_document_and_bad_threshold_is_an_error(stub, scans, capsys):
    rc, out = _run(["detect", "--input", str(scans / "a.npy"), "--json", "--no-calibrate"])
    doc = json.loads(out)
    # no --score-thresh: the checkpoint's reporting threshold (0.3 for a model without one) drops the 0.05 box
    assert rc == 0 and out.startswith("{\n") and len(doc["detections"]) == 3
    assert doc["score_thresh"] == {name: 0.3 for name in doc["score_thresh"]}
    rc, text = _run(["detect", "--input", str(scans / "a.npy"), "--no-calibrate"])
    assert "3 detections" in text and "score >= 0.3, the checkpoint's default" in text
    bad = ["detect", "--input", str(scans / "a.npy"), "--no-calibrate", "--score-thresh"]
    _user_mistake(
        capsys, [*bad, "van:0.3"], "--score-thresh van:0.3: score threshold for 'van': no such class"
    )
    _user_mistake(capsys, [*bad, "0.2,car:x"], "'x' is not a number")
    _user_mistake(capsys, [*bad, "1.5"], "outside [0, 1]")


def test_png_folder_and_extent(stub, scans, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from matplotlib.image import imread

    rc, out = _run(["detect", "--input", str(scans / "a.npy"), str(scans / "b.npy"), "--no-calibrate",
                    "--png", str(tmp_path / "png"), "--extent", "15"])  # fmt: skip
    assert rc == 0 and out.count("3 detections from") == 2  # the default threshold drops the 0.05 box
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == ["a.png", "b.png"]
    rc, _ = _run(
        ["detect", "--input", str(scans / "a.npy"), "--no-calibrate", "--png", str(tmp_path / "w.png")]
    )
    wide, narrow = imread(tmp_path / "w.png"), imread(tmp_path / "png" / "a.png")
    assert wide.shape == narrow.shape and np.abs(wide - narrow).sum() > 1000  # a 15 m view differs from 50 m
    _user_mistake(
        capsys, ["detect", "--input", str(scans / "a.npy"), "--extent", "0"], "--extent must be > 0"
    )


def test_png_title_names_the_file_and_threshold(stub, scans, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    import fsd.viz

    seen: list[dict] = []
    real = fsd.viz.render_bev
    monkeypatch.setattr(fsd.viz, "render_bev", lambda *a, **k: seen.append(k) or real(*a, **k))
    png = tmp_path / "a.png"
    argv = ["detect", "--input", str(scans / "a.npy"), "--no-calibrate", "--png", str(png)]
    for thresh in ([], ["--score-thresh", "car:0.4"]):
        assert _run([*argv, *thresh])[0] == 0
    assert [(k["title"], k["subtitle"]) for k in seen] == [
        ("a.npy", "score >= 0.3, the checkpoint's default"), ("a.npy", "score >= car:0.4"),
    ]  # fmt: skip
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_bad_file_in_folder_is_reported_and_skipped(stub, scans, capsys):
    (scans / "broken.npy").write_bytes(b"not numpy")
    rc, out = _run(["detect", "--input", str(scans), "--json", "--no-calibrate"])
    assert rc == 1 and len(out.splitlines()) == 3
    err = capsys.readouterr().err
    assert "error: " in err and "broken.npy" in err
    _user_mistake(capsys, ["detect", "--input", str(scans / "*.pcd")], "matches no file")
    _user_mistake(capsys, ["detect", "--input", str(scans / "missing.npy")], "no such file or folder")
    # one broken file on its own is a user mistake too, not a traceback
    _user_mistake(capsys, ["detect", "--input", str(scans / "broken.npy")], "broken.npy")


def test_closed_stdout_ends_quietly_with_141(scans):
    """`fsd detect FOLDER --json | head -n 1`: no traceback, exit status 128 + SIGPIPE."""
    for i in range(30):
        np.save(scans / f"s{i:02d}.npy", np.zeros((10, 4), np.float32))
    code = STUB + (
        "fsd.detector.load_detector = lambda *a, **k: Stub(delay_s=0.01)\n"
        "from fsd.cli import main\n"
        f"raise SystemExit(main(['detect', '--input', {str(scans)!r}, '--json', '--no-calibrate']))\n"
    )
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()  # what head does after its first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == EXIT_BROKEN_PIPE, err
    assert json.loads(first)["detections"] and "Traceback" not in err and "BrokenPipe" not in err
