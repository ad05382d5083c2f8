"""`fsd sample`: a simulated scan in a sensor's own frame, that `fsd detect` reads and calibrates like a real one."""

from __future__ import annotations

import numpy as np

from fsd.cli import main


def test_sample_then_detect(tmp_path, capsys):
    out = tmp_path / "sample.bin"
    assert main(["sample", "--out", str(out), "--seed", "3"]) == 0
    said = capsys.readouterr().out
    assert said.startswith(f"wrote {out}:") and "fsd detect --input" in said
    pts = np.fromfile(out, dtype="<f4").reshape(-1, 4)
    assert len(pts) > 50_000
    ground = np.percentile(pts[np.hypot(pts[:, 0], pts[:, 1]) < 15, 2], 5)
    assert -2.2 < ground < -1.4  # the sensor frame: ground 1.6-2.0 m below the origin
    assert main(["detect", "--input", str(out), "--json"]) == 0
    doc = capsys.readouterr().out
    import json

    doc = json.loads(doc)
    assert doc["mount"]["status"] == "ok" and 1.5 < doc["mount"]["height_m"] < 2.1
    assert len(doc["detections"]) >= 3


def test_sample_refuses_other_suffixes(tmp_path, capsys):
    assert main(["sample", "--out", str(tmp_path / "s.pcd")]) == 2
    assert "raw .bin" in capsys.readouterr().err
