"""Bird's-eye-view rendering of a point cloud with detections and ground-truth boxes, written as a PNG.

matplotlib is optional (the ``viz`` extra) and imported only inside ``bev_figure``; it renders through
the Agg canvas directly, without pyplot, so it never touches a GUI backend or global figure state.

The image explains itself: axes in metres (canonical frame, x forward, y left, seen from above), a title
with the input's name, the number of detections and the score threshold, a legend with one entry per
class drawn, the dashed ground truth and the sensor, and a colour bar for the points' height.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fsd.structures import BOX_DIM, CLASS_NAMES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# detection colour per class index (cycled); a label outside class_names is grey
PALETTE = ("#ff7f0e", "#d62728", "#9467bd", "#17becf", "#e377c2", "#bcbd22", "#8c564b")
UNKNOWN_COLOUR = "#aaaaaa"


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """BEV corners [M, 4, 2] of boxes [M, 7] (front-left, rear-left, rear-right, front-right), metres."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    half = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # [4, 2] in (l, w) units
    local = half[None] * b[:, None, 3:5]  # [M, 4, 2]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s + b[:, None, 0]  # [M, 4]
    y = local[..., 0] * s + local[..., 1] * c + b[:, None, 1]  # [M, 4]
    return np.stack([x, y], axis=-1)  # [M, 4, 2]


def _extent(points: np.ndarray, boxes: list[np.ndarray]) -> float:
    parts = [np.percentile(np.abs(points[:, :2]), 99.0)] if len(points) else [0.0]
    parts += [
        float((np.abs(b[:, :2]).max(axis=1) + b[:, 3:5].max(axis=1) / 2).max()) + 3.0 for b in boxes if len(b)
    ]
    return float(max(10.0, *parts))


def render_bev(
    path: str | Path,
    points: np.ndarray,
    boxes: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    gt_boxes: np.ndarray | None = None,
    class_names: tuple[str, ...] = CLASS_NAMES,
    extent_m: float | None = None,
    z_range: tuple[float, float] = (-0.5, 3.0),
    title: str | None = None,
    *,
    subtitle: str | None = None,
) -> Path:
    """Write a BEV PNG of ``bev_figure(...)`` (same arguments) to ``path``; returns the path written.

    ``title`` names the picture (``fsd detect`` passes the input file's name); ``subtitle`` follows the
    detection count on the second title line (``fsd detect`` passes the score threshold applied).
    """
    fig = bev_figure(points, boxes, labels, scores, gt_boxes, class_names, extent_m, z_range, title,
                     subtitle=subtitle)  # fmt: skip
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", facecolor="black")
    return path


def bev_figure(
    points: np.ndarray,
    boxes: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    scores: np.ndarray | None = None,
    gt_boxes: np.ndarray | None = None,
    class_names: tuple[str, ...] = CLASS_NAMES,
    extent_m: float | None = None,
    z_range: tuple[float, float] = (-0.5, 3.0),
    title: str | None = None,
    *,
    subtitle: str | None = None,
) -> Figure:
    """A BEV matplotlib Figure (1200 x 1200 px, Agg canvas): points [N, >=3] as dots coloured by z,
    detections and GT boxes [M, 7] from above.

    Detections are solid oriented rectangles coloured by class, with a heading tick from the centre to the
    front edge and a "class score" caption; gt_boxes are dashed white. labels [M] int64 index class_names
    (-1 or out of range shows as a grey "?"); scores [M] in [0, 1]. The view is the square [-e, e]^2 around
    the sensor with e = ``extent_m`` or, when None, fitted to the 99th percentile of |x|, |y| and all boxes.
    Points are coloured over ``z_range`` metres (canonical frame: ground at 0), keyed by a colour bar.

    The axes are in metres, x forward (to the right) and y left (up). The title is ``title`` (when given)
    over a line "N detections" (and how many lie outside the view) followed by ``subtitle``. The legend
    has one entry per class drawn (in its colour), "ground truth" when there are gt_boxes, and the sensor;
    its title says what the box labels and heading ticks show.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
    except ImportError as exc:
        raise ImportError("render_bev needs matplotlib: pip install 'fsd-service[viz]'") from exc

    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be [N, >=3], got {pts.shape}")
    det = (
        np.zeros((0, BOX_DIM)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    )
    gt = (
        np.zeros((0, BOX_DIM))
        if gt_boxes is None
        else np.asarray(gt_boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    )
    labels = np.full(len(det), -1, np.int64) if labels is None else np.asarray(labels).reshape(-1)
    if len(labels) != len(det):
        raise ValueError(f"{len(det)} boxes but {len(labels)} labels")
    if scores is not None and len(scores) != len(det):
        raise ValueError(f"{len(det)} boxes but {len(scores)} scores")
    extent = _extent(pts, [det, gt]) if extent_m is None else float(extent_m)
    if extent <= 0:
        raise ValueError(f"extent_m must be > 0, got {extent_m}")

    fig = Figure(figsize=(8, 8), dpi=150, facecolor="black")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.09, 0.08, 0.80, 0.80), facecolor="black")  # square: aspect 1 fills it
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.tick_params(colors="0.6", labelsize=7)
    ax.set_xlabel("x forward (m)", color="0.75", fontsize=8)
    ax.set_ylabel("y left (m)", color="0.75", fontsize=8)
    for spine in ax.spines.values():
        spine.set_color("0.3")
    inside = (np.abs(pts[:, 0]) <= extent) & (np.abs(pts[:, 1]) <= extent)
    view = pts[inside]
    dots = ax.scatter(view[:, 0], view[:, 1], c=np.clip(view[:, 2], *z_range), cmap="viridis",
                      vmin=z_range[0], vmax=z_range[1], s=0.3, linewidths=0, rasterized=True)  # fmt: skip
    ax.plot([0], [0], marker="^", color="red", markersize=5)  # the sensor, pointing +x

    # the colour bar: the points' height, beside the axes
    cax = fig.add_axes((0.905, 0.08, 0.015, 0.80))
    bar = fig.colorbar(dots, cax=cax)
    bar.set_label("point height z (m)", color="0.75", fontsize=8)
    bar.ax.tick_params(colors="0.6", labelsize=7)
    bar.outline.set_edgecolor("0.3")

    if len(gt):
        corners = box_corners_bev(gt)
        loops = np.concatenate([corners, corners[:, :1]], axis=1)  # [M, 5, 2]
        ax.add_collection(LineCollection(list(loops), colors="white", linewidths=0.9, linestyles="--"))
    handles: list[Line2D] = []  # the legend: classes drawn, ground truth, the sensor
    if len(det):
        colours = [
            PALETTE[int(lab) % len(PALETTE)] if 0 <= lab < len(class_names) else UNKNOWN_COLOUR
            for lab in labels
        ]
        corners = box_corners_bev(det)
        loops = np.concatenate([corners, corners[:, :1]], axis=1)  # [M, 5, 2]
        ax.add_collection(LineCollection(list(loops), colors=colours, linewidths=1.1))
        front = corners[:, [0, 3]].mean(axis=1)  # [M, 2] middle of the front edge
        ticks = np.stack([det[:, :2], front], axis=1)  # [M, 2, 2]
        ax.add_collection(LineCollection(list(ticks), colors=colours, linewidths=1.1))
        for i, (box, colour) in enumerate(zip(det, colours, strict=True)):
            if abs(box[0]) > extent or abs(box[1]) > extent:
                continue
            lab = int(labels[i])
            text = class_names[lab] if 0 <= lab < len(class_names) else "?"
            if scores is not None:
                text += f" {float(scores[i]):.2f}"
            ax.text(
                box[0], box[1] + box[4] / 2 + 0.3, text, color=colour, fontsize=5, ha="center", va="bottom"
            )
        for v in sorted({int(v) for v in labels if 0 <= v < len(class_names)}):
            handles.append(
                Line2D([], [], color=PALETTE[v % len(PALETTE)], linewidth=1.5, label=class_names[v])
            )
        if any(not 0 <= v < len(class_names) for v in labels):
            handles.append(Line2D([], [], color=UNKNOWN_COLOUR, linewidth=1.5, label="? (unknown class)"))
    if len(gt):
        handles.append(Line2D([], [], color="white", linewidth=0.9, linestyle="--", label="ground truth"))
    handles.append(Line2D([], [], color="red", marker="^", linestyle="none", markersize=5, label="sensor"))
    key = "box label = class score" if scores is not None else "box label = class"
    legend = ax.legend(
        handles=handles, loc="upper right", fontsize=7, title=f"{key}\ntick from centre = heading",
        title_fontsize=6, facecolor="black", edgecolor="0.4", framealpha=0.75, labelcolor="linecolor",
    )  # fmt: skip
    legend.get_title().set_color("0.75")
    legend.get_title().set_multialignment("center")

    outside = int(np.sum((np.abs(det[:, 0]) > extent) | (np.abs(det[:, 1]) > extent)))
    count = f"{len(det)} detection{'' if len(det) == 1 else 's'}"
    if outside:
        count += f" ({outside} outside the view)"
    heading = ", ".join([count, *([subtitle] if subtitle else [])])
    ax.set_title(heading if not title else f"{title}\n{heading}", color="0.85", fontsize=9)
    return fig
