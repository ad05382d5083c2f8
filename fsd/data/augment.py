"""Training augmentation applied jointly to points and boxes (the official FSD pipeline, paper Sec. 4).

Steps, in the official order: ground-truth sampling (paste objects from a database of other frames), BEV
flips (about the x and the y axis, p = 0.5 each), then a global rotation about z, uniform scale and
Gaussian translation; optionally (``tilt_std`` > 0, off by default) a small roll and pitch of the whole cloud about
the origin, so a detector meets the ground slightly off level, as it does under a mounting estimate off by a
degree (boxes keep their yaw-only orientation; ``num_points`` is recounted). Everything is numpy and deterministic
given the ``np.random.Generator``; frames are never modified in place. Transforms preserve which points lie in
which box, so ``num_points`` is kept by the rigid steps and recounted after pasting.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np

from fsd.sim.scene import rects_overlap
from fsd.sim.simulate import points_in_boxes
from fsd.structures import CLASS_NAMES, Frame, wrap_angle


@dataclass(frozen=True)
class GTDatabase:
    """Objects cut out of labelled frames: their points relative to the box centre, box and label.

    points: [P, F] float32, xyz relative to the box's gravity centre (other columns as recorded);
    offsets: [E + 1] int64, entry e owns points[offsets[e]:offsets[e + 1]]; boxes: [E, 7] float32 at the
    source position; labels: [E] int64 into CLASS_NAMES.
    """

    points: np.ndarray
    offsets: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)

    def entry_points(self, e: int) -> np.ndarray:
        """Points [n, F] of entry e, relative to its box centre."""
        return self.points[self.offsets[e] : self.offsets[e + 1]]

    @staticmethod
    def build(frames: Iterable[Frame], min_points: int = 5) -> GTDatabase:
        """Collect every labelled object with at least min_points points inside its box."""
        pts, boxes, labels, sizes = [], [], [], []
        num_features = None
        for frame in frames:
            num_features = frame.points.shape[1]
            keep = frame.labels >= 0
            fb, fl = frame.boxes[keep], frame.labels[keep]
            inside = points_in_boxes(frame.points, fb)  # [N, M]
            for j in np.nonzero(inside.sum(axis=0) >= min_points)[0]:
                p = frame.points[inside[:, j]].copy()
                p[:, :3] -= fb[j, :3]
                pts.append(p)
                boxes.append(fb[j])
                labels.append(fl[j])
                sizes.append(len(p))
        num_features = 4 if num_features is None else num_features
        return GTDatabase(
            points=np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, num_features), np.float32),
            offsets=np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            boxes=np.array(boxes, dtype=np.float32).reshape(-1, 7),
            labels=np.array(labels, dtype=np.int64),
        )


def _bev(boxes: np.ndarray) -> np.ndarray:
    """BEV rectangles [M, 5] (x, y, l, w, yaw) of boxes [M, 7]."""
    return np.asarray(boxes, dtype=np.float64)[:, [0, 1, 3, 4, 6]]


def _recount(frame: Frame) -> np.ndarray:
    return points_in_boxes(frame.points, frame.boxes).sum(axis=0).astype(np.int64)


def gt_sample(frame: Frame, db: GTDatabase, rng: np.random.Generator, max_per_class: dict[str, int]) -> Frame:
    """Paste up to max_per_class[name] database objects per class at their recorded positions.

    A candidate is kept only if its BEV footprint overlaps neither an existing box nor an earlier pasted
    one. Original points inside kept boxes are removed before their points are added.
    """
    if len(db) == 0 or not max_per_class:
        return frame
    taken = _bev(frame.boxes)  # [M, 5]
    new_boxes, new_labels, new_pts = [], [], []
    for name, count in max_per_class.items():
        label = CLASS_NAMES.index(name)
        pool = np.nonzero(db.labels == label)[0]
        if count <= 0 or len(pool) == 0:
            continue
        for e in rng.choice(pool, size=min(count, len(pool)), replace=False):
            rect = _bev(db.boxes[e : e + 1])[0]
            if rects_overlap(rect, taken).any():
                continue
            taken = np.concatenate([taken, rect[None]])
            new_boxes.append(db.boxes[e])
            new_labels.append(label)
            p = db.entry_points(int(e)).copy()
            p[:, :3] += db.boxes[e, :3]
            new_pts.append(p)
    if not new_boxes:
        return frame
    pasted = np.array(new_boxes, dtype=np.float32)
    keep = ~points_in_boxes(frame.points, pasted).any(axis=1)
    extra = np.concatenate(new_pts)
    if extra.shape[1] != frame.points.shape[1]:
        raise ValueError(f"database points have {extra.shape[1]} columns, the frame {frame.points.shape[1]}")
    out = replace(
        frame,
        points=np.concatenate([frame.points[keep], extra]).astype(np.float32),
        boxes=np.concatenate([frame.boxes, pasted]).astype(np.float32),
        labels=np.concatenate([frame.labels, np.array(new_labels, dtype=np.int64)]),
    )
    return replace(out, num_points=_recount(out))


def flip_x(frame: Frame) -> Frame:
    """Mirror across the x axis (y -> -y, the BEV "horizontal" flip); yaw -> -yaw."""
    pts = frame.points.copy()
    pts[:, 1] = -pts[:, 1]
    boxes = frame.boxes.copy()
    boxes[:, 1] = -boxes[:, 1]
    boxes[:, 6] = wrap_angle(-boxes[:, 6].astype(np.float64))
    return replace(frame, points=pts, boxes=boxes)


def flip_y(frame: Frame) -> Frame:
    """Mirror across the y axis (x -> -x, the BEV "vertical" flip); yaw -> pi - yaw."""
    pts = frame.points.copy()
    pts[:, 0] = -pts[:, 0]
    boxes = frame.boxes.copy()
    boxes[:, 0] = -boxes[:, 0]
    boxes[:, 6] = wrap_angle(np.pi - boxes[:, 6].astype(np.float64))
    return replace(frame, points=pts, boxes=boxes)


def random_flip(frame: Frame, rng: np.random.Generator, prob: float = 0.5) -> Frame:
    """Flip across the x axis and/or the y axis, each with probability prob."""
    fx, fy = rng.uniform(size=2) < prob
    if fx:
        frame = flip_x(frame)
    if fy:
        frame = flip_y(frame)
    return frame


def rotate_scale_translate(frame: Frame, angle: float, scale: float, translation: np.ndarray) -> Frame:
    """Rotate about z by angle (rad), scale about the origin, then translate by [3] metres."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pts = frame.points.copy()
    xyz = frame.points[:, :3].astype(np.float64) @ rot.T * scale + translation  # [N, 3]
    pts[:, :3] = xyz
    boxes = frame.boxes.astype(np.float64)  # [M, 7]
    boxes[:, :3] = boxes[:, :3] @ rot.T * scale + translation
    boxes[:, 3:6] *= scale
    boxes[:, 6] = wrap_angle(boxes[:, 6] + angle)
    return replace(frame, points=pts.astype(np.float32), boxes=boxes.astype(np.float32))


def global_rot_scale_trans(
    frame: Frame,
    rng: np.random.Generator,
    rot: tuple[float, float] = (-np.pi / 4, np.pi / 4),
    scale: tuple[float, float] = (0.95, 1.05),
    trans_std: tuple[float, float, float] = (0.0, 0.0, 0.2),
) -> Frame:
    """Global rotation U(rot) about z, scale U(scale) and translation N(0, trans_std) per axis."""
    angle = rng.uniform(*rot)
    factor = rng.uniform(*scale)
    translation = rng.normal(0.0, 1.0, 3) * np.asarray(trans_std, dtype=np.float64)
    return rotate_scale_translate(frame, angle, factor, translation)


@dataclass(frozen=True)
class AugmentConfig:
    """Switches and ranges of the training augmentation (defaults: the official FSD / mmdet3d values)."""

    # Ground-truth sampling: objects pasted per class (small counts, as in the official configs).
    gt_sample: bool = True
    sample_counts: tuple[tuple[str, int], ...] = (
        ("car", 2),
        ("truck", 1),
        ("bus", 1),
        ("pedestrian", 2),
        ("cyclist", 2),
    )
    # BEV flips about the x and the y axis, each with this probability.
    flip_prob: float = 0.5
    # Global rotation (rad), scale factor and translation std (m, per axis).
    rot_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)
    scale_range: tuple[float, float] = (0.95, 1.05)
    trans_std: tuple[float, float, float] = (0.0, 0.0, 0.2)
    # Roll and pitch, each N(0, tilt_std) rad clipped at 3 std, of the whole cloud (0: off; not in the official recipe).
    tilt_std: float = 0.0

    @staticmethod
    def disabled() -> AugmentConfig:
        """No augmentation (the official last epoch, and evaluation)."""
        return AugmentConfig(
            gt_sample=False,
            flip_prob=0.0,
            rot_range=(0.0, 0.0),
            scale_range=(1.0, 1.0),
            trans_std=(0.0, 0.0, 0.0),
        )


def tilt(frame: Frame, roll: float, pitch: float) -> Frame:
    """Roll (about x) then pitch (about y) the points and box centres about the origin, rad; boxes keep their size
    and yaw (gravity-aligned boxes of a slightly tilted scene); num_points is recounted."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rot = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]]
    )
    pts = frame.points.copy()
    pts[:, :3] = (frame.points[:, :3].astype(np.float64) @ rot.T).astype(np.float32)
    boxes = frame.boxes.astype(np.float64)
    boxes[:, :3] = boxes[:, :3] @ rot.T
    out = replace(frame, points=pts, boxes=boxes.astype(np.float32))
    return replace(out, num_points=_recount(out))


def random_tilt(frame: Frame, rng: np.random.Generator, std: float) -> Frame:
    """tilt() by roll and pitch drawn from N(0, std) rad, clipped at 3 std."""
    roll, pitch = np.clip(rng.normal(0.0, std, 2), -3 * std, 3 * std)
    return tilt(frame, float(roll), float(pitch))


def augment(
    frame: Frame, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig(), db: GTDatabase | None = None
) -> Frame:
    """The full training augmentation: GT sampling (when a database is given), flips, rot/scale/trans, tilt."""
    if frame.num_points is None:
        frame = replace(frame, num_points=_recount(frame))
    if cfg.gt_sample and db is not None:
        frame = gt_sample(frame, db, rng, dict(cfg.sample_counts))
    frame = random_flip(frame, rng, cfg.flip_prob)
    frame = global_rot_scale_trans(frame, rng, cfg.rot_range, cfg.scale_range, cfg.trans_std)
    if cfg.tilt_std > 0:
        frame = random_tilt(frame, rng, cfg.tilt_std)
    return frame
