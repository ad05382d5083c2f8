"""render_bev writes a real PNG with points, detections and dashed GT boxes."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.image import imread  # noqa: E402

from fsd.structures import CLASS_NAMES  # noqa: E402
from fsd.viz import box_corners_bev, render_bev  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_box_corners_bev():
    c = box_corners_bev(np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0], [0, 0, 0, 4.0, 2.0, 1.5, np.pi / 2]]))
    np.testing.assert_allclose(c[0], [[3, 3], [-1, 3], [-1, 1], [3, 1]], atol=1e-12)
    np.testing.assert_allclose(c[1], [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    assert box_corners_bev(np.zeros((0, 7))).shape == (0, 4, 2)


def test_render_bev_writes_png_and_draws_boxes(tmp_path):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-30, 30, (3000, 2)), rng.uniform(0, 2, 3000), rng.uniform(0, 1, 3000)])
    boxes = np.array([[10.0, 5.0, 0.8, 4.5, 1.9, 1.6, 0.3], [-8.0, -4.0, 0.9, 0.8, 0.7, 1.8, 2.0]])
    plain = render_bev(tmp_path / "plain.png", pts, extent_m=40)
    drawn = render_bev(
        tmp_path / "sub" / "drawn.png", pts, boxes, labels=np.array([0, 3]), scores=np.array([0.9, 0.4]),
        gt_boxes=boxes + [0.5, 0, 0, 0, 0, 0, 0], extent_m=40, title="test",
    )  # fmt: skip
    for p in (plain, drawn):
        assert p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 10_000
    a, b = imread(plain), imread(drawn)
    assert a.shape == b.shape == (1200, 1200, 4)
    assert np.abs(a - b).sum() > 100  # the boxes changed pixels


def test_render_bev_edge_cases(tmp_path):
    out = render_bev(tmp_path / "empty.png", np.zeros((0, 3)))
    assert out.read_bytes()[:8] == PNG_MAGIC
    one = render_bev(
        tmp_path / "one.png", np.array([[1.0, 1.0, 0.0]]), boxes=np.array([[1, 1, 0, 4, 2, 1.5, 0]])
    )
    assert one.stat().st_size > 0
    with pytest.raises(ValueError, match="points must be"):
        render_bev(tmp_path / "x.png", np.zeros((5, 2)))
    with pytest.raises(ValueError, match="labels"):
        render_bev(tmp_path / "x.png", np.zeros((5, 3)), boxes=np.zeros((2, 7)), labels=np.zeros(1, np.int64))


def test_render_real_frame(real_dir, tmp_path):
    from fsd.data.readers import read_frame

    f = read_frame(real_dir / "kitti/training/velodyne/000001.bin")
    out = render_bev(
        tmp_path / "kitti.png", f.points, f.boxes, f.labels, np.ones(len(f.boxes)), f.boxes, extent_m=50
    )
    assert out.stat().st_size > 50_000


def test_bev_figure_explains_itself(tmp_path):
    """Axes in metres, a title with the file, count and threshold, a legend keyed to classes and GT."""
    from fsd.viz import PALETTE, bev_figure

    pts = np.random.default_rng(1).uniform(-20, 20, (500, 4))
    boxes = np.array([[5.0, 2, 0.8, 4, 2, 1.5, 0], [-6, 3, 0.9, 1, 1, 1.8, 0], [8, -4, 0.8, 4, 2, 1.5, 1]])
    labels, scores = np.array([3, 0, 0]), np.array([0.4, 0.9, 0.6])

    fig = bev_figure(pts, boxes, labels, scores, gt_boxes=boxes[:2], extent_m=30, title="000001.bin",
                     subtitle="score >= 0.3, the checkpoint's default")  # fmt: skip
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x forward (m)" and ax.get_ylabel() == "y left (m)"
    assert ax.get_title() == "000001.bin\n3 detections, score >= 0.3, the checkpoint's default"
    legend = ax.get_legend()
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts == ["car", "pedestrian", "ground truth", "sensor"]  # one per class present, in class order
    colours = [h.get_color() for h in legend.legend_handles]
    assert colours[:2] == [PALETTE[0], PALETTE[3]] and colours[2] == "white"
    assert legend.legend_handles[2].get_linestyle() == "--"
    assert "class score" in legend.get_title().get_text() and "heading" in legend.get_title().get_text()
    assert [t.get_text() for t in ax.get_xticklabels()] and fig.axes[1].get_ylabel() == "point height z (m)"

    # no ground truth, no scores, a box out of view and an unknown label: the legend and title follow
    fig = bev_figure(pts, boxes, np.array([4, -1, 4]), extent_m=5.5)
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["cyclist", "? (unknown class)", "sensor"]
    assert "score" not in legend.get_title().get_text()
    assert fig.axes[0].get_title() == "3 detections (2 outside the view)"

    # render_bev passes the new keyword through and still writes the PNG at the same size
    out = render_bev(tmp_path / "t.png", pts, boxes, labels, scores, boxes[:2], extent_m=30, title="a.bin",
                     subtitle="score >= 0.5")  # fmt: skip
    assert out.read_bytes()[:8] == PNG_MAGIC and imread(out).shape == (1200, 1200, 4)
    with pytest.raises(TypeError):
        render_bev(tmp_path / "u.png", pts, None, None, None, None, CLASS_NAMES, 30, (-0.5, 3), "t", "sub")
