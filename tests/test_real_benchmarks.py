"""benchmarks/real_frames.py, real_misses.py, sim_vs_real.py and sim_bootstrap.py: their numbers come from the real evaluation
code."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.real_frames import score_set  # noqa: E402
from benchmarks.real_misses import misses  # noqa: E402
from benchmarks.sim_bootstrap import format_bootstrap  # noqa: E402
from benchmarks.sim_vs_real import frame_stats  # noqa: E402
from benchmarks.sim_vs_real import main as sim_vs_real_main  # noqa: E402
from fsd.structures import CLASS_NAMES, Frame  # noqa: E402


def _frame():
    rng = np.random.default_rng(0)
    pts = np.concatenate(
        [rng.uniform(-30, 30, (1000, 2)), rng.uniform(0, 3, (1000, 1)), np.zeros((1000, 1))], 1
    )
    boxes = np.array([[20, 0, 0.8, 4, 2, 1.6, 0], [0, 18, 0.9, 0.6, 0.6, 1.8, 0], [60, 0, 0.8, 4, 2, 1.6, 0]])
    labels = np.array([CLASS_NAMES.index("car"), CLASS_NAMES.index("pedestrian"), CLASS_NAMES.index("car")])
    return Frame(pts.astype(np.float32), boxes.astype(np.float32), labels, "sim/0", np.array([120, 40, 9]))


def test_frame_stats_counts_what_it_says():
    s = frame_stats([_frame()])
    assert s["points_per_frame"] == 1000
    assert s["share_above_2m"] == pytest.approx(1 / 3, abs=0.05)
    assert s["share_below_0_3m"] == pytest.approx(0.1, abs=0.03)
    assert (s["vehicle_points_15_25m"], s["vehicles_15_25m"]) == (120, 1)  # the 60 m car is outside 15-25 m
    assert (s["pedestrian_points_15_25m"], s["pedestrians_15_25m"]) == (40, 1)


def test_score_set_runs_the_real_evaluation_with_the_stability_block():
    from fsd.detector import load_detector
    from fsd.sim import SimConfig, SimDataset

    frames = [SimDataset("test", 1, SimConfig.training())[0]]
    result = score_set(load_detector("cpu"), frames, 0.3)
    assert result["num_frames"] == 1 and result["groups"]["vehicle"]["num_gt"] > 0
    assert result["groups"]["vehicle"]["ap"] > 0.3  # the shipped model finds simulated cars
    assert set(result["stability"]) == {"lift_1cm", "shift_4cm", "shift_4.8m"}


def test_sim_vs_real_prints_a_row_per_source(capsys, tmp_path):
    assert (
        sim_vs_real_main(
            ["--sim-frames", "1", "--presets", "training", "--sets", "", "--json", str(tmp_path / "s.json")]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "| sim training | 1 |" in out
    assert (tmp_path / "s.json").exists()


def test_choose_checkpoint_picks_the_best_mean_of_vehicle_and_pedestrian_ap(tmp_path, capsys):
    import hashlib
    import json

    from benchmarks.choose_checkpoint import cache_path
    from benchmarks.choose_checkpoint import main as choose

    empty = hashlib.sha256(b"").hexdigest()  # every checkpoint file below is empty: never loaded

    def real(vehicle, pedestrian, fp, digest=empty):
        groups = {"vehicle": {"ap": vehicle}, "pedestrian": {"ap": pedestrian}, "cyclist": {"ap": None}}
        result = {"groups": groups, "fp_per_frame": fp, "score_thresh": 0.3}
        return {"real": result, "sha256": digest, "data": "av1-val:x"}

    for step, (v, p, fp) in {1: (0.9, 0.2, 1.0), 2: (0.8, 0.5, 2.0), 3: (0.95, 0.3, 1.0)}.items():
        (tmp_path / f"step_{step:06d}.pt").write_bytes(b"")  # cached results below: never loaded
        (tmp_path / f"step_{step:06d}_av1-val.json").write_text(json.dumps(real(v, p, fp)))
    assert choose(["--run", str(tmp_path), "--data", "av1-val:x", "--print-path"]) == 0
    assert capsys.readouterr().out.strip().endswith("step_000002.pt")
    assert choose(["--run", str(tmp_path), "--data", "av1-val:x", "--print-path", "--max-fp", "1.5"]) == 0
    assert capsys.readouterr().out.strip().endswith("step_000003.pt")  # step 2 has too many false positives
    with pytest.raises(SystemExit, match="at most 0.5 false positives"):
        choose(["--run", str(tmp_path), "--data", "av1-val:x", "--max-fp", "0.5"])
    extra = (
        tmp_path / "other" / "avg.pt"
    )  # --extra: a checkpoint outside the run's step_*.pt joins the choice
    extra.parent.mkdir()
    extra.write_bytes(b"")
    cache = cache_path(tmp_path, extra, "av1-val", empty)
    assert cache.parent == tmp_path  # an --extra checkpoint's result is cached in the run folder
    cache.write_text(json.dumps(real(0.95, 0.6, 1.0)))
    assert choose(["--run", str(tmp_path), "--data", "av1-val:x", "--print-path", "--extra", str(extra)]) == 0
    assert capsys.readouterr().out.strip().endswith("avg.pt")
    assert not list(extra.parent.glob("*.json"))
    # a cached result of other file content or another split is not used: the empty file is then loaded
    for stale in (real(0.95, 0.6, 1.0, digest="0" * 64), {**real(0.95, 0.6, 1.0), "data": "av1-val:y"}):
        cache.write_text(json.dumps(stale))
        with pytest.raises(Exception):  # noqa: B017 - torch cannot load an empty checkpoint
            choose(["--run", str(tmp_path), "--data", "av1-val:x", "--print-path", "--extra", str(extra)])
    cache.unlink()
    # a run stopped at step 2, or its checkpoints at every second step only: step 3 is not a candidate
    base = ["--run", str(tmp_path), "--data", "av1-val:x", "--print-path", "--max-fp", "1.5"]
    assert choose([*base, "--max-step", "2"]) == 0
    assert capsys.readouterr().out.strip().endswith("step_000001.pt")
    with pytest.raises(SystemExit, match="at most 1.5 false positives"):
        choose([*base, "--every", "2"])  # step 2 alone, with too many false positives
    with pytest.raises(SystemExit, match="real validation"):
        choose(["--run", str(tmp_path), "--data", "sim:val"])


def test_tune_real_candidates_override_what_they_name():
    """tune_real's candidates: grouping keys go to the grouping, flat_block to the encoder, final_score to the
    inference config; the base config is left as it was."""
    from benchmarks.tune_real import candidates, with_settings
    from fsd.config import PRESETS

    base = PRESETS["cpu"]
    cands = candidates(base)
    product = with_settings(base, cands["product"])
    assert product.test.final_score == "product" and base.test.final_score == "iou"
    assert product.grouping == base.grouping and product.encoder == base.encoder
    local = with_settings(base, cands["product local k8"])
    assert local.test.final_score == "product" and local.grouping.fg_voxel_k == 8
    assert with_settings(base, cands["window"]).encoder.flat_block == 1
    rois = with_settings(base, cands["local k8 rois300"])
    assert rois.correction.max_proposals == 300 and base.correction.max_proposals != 300
    assert rois.grouping.fg_voxel_k == 8 and rois.grouping.max_groups == 1000
    assert cands["product"] == {"final_score": "product"}  # with_settings copies: the candidate is untouched


def test_average_checkpoints_means_float_tensors_and_keeps_the_newest_rest(tmp_path):
    import torch

    from benchmarks.average_checkpoints import average_state
    from benchmarks.average_checkpoints import main as average

    for step, w in ((250, 1.0), (500, 2.0), (750, 6.0)):
        state = {"w": torch.full((2, 2), w), "bn.num_batches_tracked": torch.tensor(step)}
        torch.save({"model": state, "config": {"step": step}, "step": step}, tmp_path / f"step_{step:06d}.pt")
    assert average(["--run", str(tmp_path), "--last", "2", "--out", str(tmp_path / "avg.pt")]) == 0
    out = torch.load(tmp_path / "avg.pt", weights_only=False)
    assert torch.equal(out["model"]["w"], torch.full((2, 2), 4.0))  # mean of steps 500 and 750
    assert int(out["model"]["bn.num_batches_tracked"]) == 750 and out["config"] == {"step": 750}
    assert out["averaged_from"] == ["step_000500.pt", "step_000750.pt"]
    assert (
        average(
            ["--run", str(tmp_path), "--last", "2", "--max-step", "500", "--out", str(tmp_path / "a2.pt")]
        )
        == 0
    )
    assert torch.load(tmp_path / "a2.pt", weights_only=False)["averaged_from"] == [
        "step_000250.pt",
        "step_000500.pt",
    ]
    with pytest.raises(SystemExit, match="fewer than --last 4"):
        average(["--run", str(tmp_path), "--last", "4", "--out", str(tmp_path / "x.pt")])
    with pytest.raises(ValueError, match="different architectures"):
        average_state([{"w": torch.zeros(2)}, {"v": torch.zeros(2)}])


def test_lost_by_stage_accounts_for_every_confident_box():
    from benchmarks.lost_by_stage import lost_by_stage
    from fsd.detector import load_detector
    from fsd.sim import SimConfig, SimDataset

    model = load_detector("cpu").model
    clouds = [SimDataset("test", 1, SimConfig.training())[0].points]
    still = lost_by_stage(model, clouds, 0.0, 0.3)
    assert still["boxes"] > 0 and still["kept"] == still["boxes"]  # an unmoved cloud keeps every box
    moved = lost_by_stage(model, clouds, 0.04, 0.3)
    assert moved["boxes"] == still["boxes"]
    lost = moved["proposal steady"] + moved["proposal moved"] + moved["proposal gone"]
    assert moved["kept"] + lost == moved["boxes"]
    by_size = moved["moved or gone, small group"] + moved["moved or gone, larger group"]
    assert by_size == moved["proposal moved"] + moved["proposal gone"]


def test_sim_bootstrap_table_reports_the_second_model_below_the_first():
    from fsd.evaluate import paired_bootstrap
    from fsd.structures import Detections

    car = CLASS_NAMES.index("car")
    frames, good, bad = [], [], []
    for i in range(12):
        boxes = np.array([[10 + i, 5, 0.8, 4, 2, 1.6, 0], [-20, i, 0.8, 4, 2, 1.6, 1]], np.float32)
        frames.append(Frame(np.zeros((0, 4), np.float32), boxes, np.array([car, car]), f"f{i}"))
        good.append(Detections(boxes, np.array([0.9, 0.8], np.float32), np.array([car, car])))
        bad.append(Detections(boxes[:1], np.array([0.9], np.float32), np.array([car])))
    res = paired_bootstrap([good, bad], frames, samples=30)
    table = format_bootstrap(res, ["good.pt", "bad.pt"])
    assert "| car 3D@0.5 (24 GT) | good.pt | 100.0 | 0.0 |" in table
    assert "| | bad.pt | 50.0 | 0.0 | -50.0 | -50.0 to -50.0 | 100% |" in table.replace("|  |", "| |")
    assert "car heading <30deg" in table


def test_real_misses_sorts_each_counted_object_into_found_low_score_centre_off_or_not_found():
    from fsd.structures import Detections

    car = CLASS_NAMES.index("car")
    boxes = np.array([[10, 0, 0.8, 4, 2, 1.6, 0], [20, 5, 0.8, 4, 2, 1.6, 0], [30, -5, 0.8, 4, 2, 1.6, 0],
                      [40, 10, 0.8, 7, 2.5, 3, 0], [70, 0, 0.8, 4, 2, 1.6, 0]], np.float32)  # fmt: skip
    frame = Frame(
        np.zeros((0, 4), np.float32), boxes, np.full(5, car), "f0", np.array([100, 100, 100, 100, 100])
    )
    dets = Detections(
        np.array([boxes[0], boxes[1], boxes[2] + [2, 0, 0, 0, 0, 0, 0], boxes[4]], np.float32),
        np.array([0.9, 0.2, 0.9, 0.9], np.float32),
        np.array([car] * 4),
    )
    rows = misses([dets], [frame], CLASS_NAMES, 0.4)
    assert [r["kind"] for r in rows] == ["found", "low score", "centre off", "not found"]  # 70 m: not counted
    assert rows[2]["nearest"]["distance"] == 2.0 and rows[3]["lwh"][0] == 7.0
