"""Detection evaluation: per-class 3D / BEV IoU AP, AV2-style centre-distance AP, and FSD's vehicle-length
breakdown (paper Table 3).

Definitions (all per class, over all frames):
- IoU AP (``ap_3d``, ``ap_bev`` at IoU 0.25 / 0.5 / 0.7): detections sorted by score; each is greedily matched
  (in score order, within its frame) to the still unmatched ground truth with the highest IoU >= threshold.
  A match to a real GT is a TP, no match is an FP. GT with label -1 are *ignored*: a detection matched to one
  is neither TP nor FP, and ignored GT are not counted in the recall. AP is the area under the precision
  envelope over all recall points (PASCAL VOC all-point interpolation).
- Centre AP (``ap_center``) reproduces ``av2.evaluation.detection`` (v0.3.6): per frame and class, each
  detection is assigned to its nearest GT by **3D** centre distance (av2's code uses tx, ty, tz; no distance
  gate), only the highest-scoring detection per GT can be a TP and only if the distance is below the
  threshold; AP is av2's 101-point interpolated precision, averaged over the thresholds 0.5, 1, 2, 4 m.
  As in av2, a GT is evaluated iff its centre is within 150 m and it has points (when ``Frame.num_points``
  is known); detections beyond 150 m and after the 100 best per frame and class are not evaluated.
- Length breakdown: class-agnostic vehicle AP (the union of VEHICLE_CLASSES, labels ignored among vehicles)
  at 3D IoU 0.5. For the bin [a, b), vehicle GT with length outside the bin are ignored, and unmatched
  detections whose predicted length is outside the bin are ignored.
- Heading (``heading``): per class, each ground truth with points is matched to the highest-scoring
  same-class detection whose BEV centre lies within 1 m; the full-angle heading error |wrap(yaw_d - yaw_g)|
  in [0, pi] of the matches gives the share under 30 degrees and the share flipped by more than 150 degrees.
Classes without GT get AP ``None`` (JSON-safe for NaN).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fsd.ops.boxes import bev_iou, iou_3d
from fsd.structures import CLASS_NAMES, VEHICLE_CLASSES, Detections, Frame

IOU_THRESHOLDS: tuple[float, ...] = (0.25, 0.5, 0.7)
CENTER_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
#: av2's DetectionCfg defaults.
AV2_MAX_RANGE_M = 150.0
AV2_MAX_DETS_PER_CATEGORY = 100
AV2_RECALL_SAMPLES = 101
LENGTH_BINS: tuple[tuple[float, float], ...] = ((0.0, 4.0), (4.0, 8.0), (8.0, 12.0), (12.0, math.inf))
BREAKDOWN_IOU = 0.5
HEADING_MATCH_M = 1.0
HEADING_OK_RAD = math.radians(30.0)
HEADING_FLIP_RAD = math.radians(150.0)


@dataclass(frozen=True)
class _Outcome:
    """Per-detection outcome of one matching pass: scores [D] float64, tp [D] bool, counted [D] bool."""

    scores: np.ndarray
    tp: np.ndarray
    counted: np.ndarray


def _cumulative(tp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative true and false positives [D] of score-sorted detections."""
    tp = np.asarray(tp, dtype=bool)
    return np.cumsum(tp), np.cumsum(~tp)


def voc_ap(tp: np.ndarray, num_gt: int) -> float:
    """All-point interpolated AP (PASCAL VOC 2010+): area under the precision envelope.

    tp: [D] bool, detections already sorted by descending score (ignored detections removed);
    num_gt: number of non-ignored GT. Returns nan when num_gt == 0.
    """
    if num_gt == 0 or len(tp) == 0:
        return math.nan if num_gt == 0 else 0.0
    return _envelope_area(*_cumulative(tp), num_gt)


def _envelope_area(cum_tp: np.ndarray, cum_fp: np.ndarray, num_gt: float) -> float:
    """Area under the precision envelope of a score-sorted curve given its cumulative TP and FP counts."""
    recall = cum_tp / num_gt
    precision = cum_tp / (cum_tp + cum_fp)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def av2_ap(tp: np.ndarray, num_gt: int, num_samples: int = AV2_RECALL_SAMPLES) -> float:
    """AV2's AP: VOC precision envelope sampled at ``num_samples`` recall points in [0, 1] (np.interp, right=0).

    tp: [D] bool sorted by descending score; num_gt: evaluated GT. Returns nan when num_gt == 0.
    """
    if num_gt == 0 or len(tp) == 0:
        return math.nan if num_gt == 0 else 0.0
    cum_tp, cum_fp = _cumulative(tp)
    precision = cum_tp / (cum_tp + cum_fp + np.finfo(float).eps)
    recall = cum_tp / num_gt
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    samples = np.linspace(0.0, 1.0, num_samples)
    return float(np.mean(np.interp(samples, recall, precision, right=0)))


def _greedy_match(
    iou: np.ndarray, scores: np.ndarray, gt_ignored: np.ndarray, det_ignorable: np.ndarray, threshold: float
) -> _Outcome:
    """Greedy matching within one frame.

    iou: [D, G] float; scores: [D]; gt_ignored: [G] bool; det_ignorable: [D] bool (an unmatched such
    detection is ignored instead of being an FP). Each detection, in descending score order, takes the
    unmatched GT with the highest IoU >= threshold; a match to an ignored GT makes the detection ignored.
    """
    num_det = len(scores)
    order = np.argsort(-scores, kind="stable")
    tp = np.zeros(num_det, dtype=bool)
    counted = np.ones(num_det, dtype=bool)
    taken = np.zeros(iou.shape[1], dtype=bool)
    for d in order:
        cand = np.where(taken, -1.0, iou[d]) if iou.shape[1] else iou[d]
        best = int(np.argmax(cand)) if cand.size else -1
        if best >= 0 and cand[best] >= threshold:
            taken[best] = True
            if gt_ignored[best]:
                counted[d] = False
            else:
                tp[d] = True
        elif det_ignorable[d]:
            counted[d] = False
    return _Outcome(scores.astype(np.float64), tp, counted)


def _ap_from_outcomes(outcomes: list[_Outcome], num_gt: int) -> float:
    if num_gt == 0:
        return math.nan
    if not outcomes:
        return 0.0
    scores = np.concatenate([o.scores for o in outcomes])
    tp = np.concatenate([o.tp for o in outcomes])
    counted = np.concatenate([o.counted for o in outcomes])
    order = np.argsort(-scores, kind="stable")
    return voc_ap(tp[order][counted[order]], num_gt)


def _pairwise(det_boxes: np.ndarray, gt_boxes: np.ndarray, kind: str) -> np.ndarray:
    """IoU matrix [D, G] float64 via fsd.ops.boxes."""
    a = torch.as_tensor(np.asarray(det_boxes, dtype=np.float64)).reshape(-1, 7)
    b = torch.as_tensor(np.asarray(gt_boxes, dtype=np.float64)).reshape(-1, 7)
    fn = iou_3d if kind == "3d" else bev_iou
    return fn(a, b).numpy()


def _iou_ap(
    frames_data: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    kind: str,
    thresholds: Sequence[float],
) -> dict[float, float]:
    """AP per IoU threshold. frames_data: per frame (det_boxes, det_scores, det_ignorable, gt_boxes, gt_ignored)."""
    num_gt = sum(int((~g_ign).sum()) for *_, g_ign in frames_data)
    outcomes: dict[float, list[_Outcome]] = {t: [] for t in thresholds}
    for d_boxes, d_scores, d_ign, g_boxes, g_ign in frames_data:
        if len(d_boxes) == 0:
            continue
        iou = _pairwise(d_boxes, g_boxes, kind)
        for t in thresholds:
            outcomes[t].append(_greedy_match(iou, d_scores, g_ign, d_ign, t))
    return {t: _ap_from_outcomes(outcomes[t], num_gt) for t in thresholds}


def _av2_center_ap(
    frames_data: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    thresholds: Sequence[float] = CENTER_THRESHOLDS_M,
) -> float:
    """av2's centre-distance AP for one class. frames_data: per frame (det_boxes, det_scores, gt_boxes, gt_points)."""
    num_gt = 0
    all_scores: list[np.ndarray] = []
    all_tp: list[np.ndarray] = []
    for d_boxes, d_scores, g_boxes, g_points in frames_data:
        g_norm = np.linalg.norm(g_boxes[:, :3], axis=1) if len(g_boxes) else np.zeros(0)
        g_eval = (g_norm < AV2_MAX_RANGE_M) & (g_points > 0)
        num_gt += int(g_eval.sum())
        if len(d_boxes) == 0:
            continue
        order = np.argsort(-d_scores)  # av2 uses an unstable argsort too
        d_boxes, d_scores = d_boxes[order], d_scores[order]
        d_eval = np.linalg.norm(d_boxes[:, :3], axis=1) < AV2_MAX_RANGE_M
        over = np.nonzero(np.cumsum(d_eval) > AV2_MAX_DETS_PER_CATEGORY)[0]
        if len(over):
            d_eval[over[0] :] = False
        tp = np.zeros((len(d_boxes), len(thresholds)), dtype=bool)
        dets = d_boxes[d_eval]
        gts = g_boxes[g_eval]
        if len(dets) and len(gts):
            dist = np.linalg.norm(dets[:, None, :3] - gts[None, :, :3], axis=2)  # [D, G]
            nearest = dist.argmin(axis=1)  # [D]
            nearest_dist = dist[np.arange(len(dets)), nearest]
            _, first_det = np.unique(nearest, return_index=True)  # highest-scoring det per GT
            sub = np.zeros((len(dets), len(thresholds)), dtype=bool)
            for k, t in enumerate(thresholds):
                sub[first_det, k] = nearest_dist[first_det] < t
            tp[d_eval] = sub
        all_scores.append(d_scores[d_eval])
        all_tp.append(tp[d_eval])
    if num_gt == 0:
        return math.nan
    if not all_scores or sum(len(s) for s in all_scores) == 0:
        return 0.0
    scores = np.concatenate(all_scores)
    tps = np.concatenate(all_tp)
    order = np.argsort(-scores, kind="stable")
    return float(np.mean([av2_ap(tps[order, k], num_gt) for k in range(len(thresholds))]))


def heading_errors(data: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Full-angle heading errors [T] in [0, pi] of ground truth matched to detections.

    data: per frame (det_boxes [D, 7], det_scores [D], gt_boxes [G, 7]) of one class. Each GT takes the
    highest-scoring detection whose BEV centre is within HEADING_MATCH_M (a detection may serve several GT).
    """
    errors = []
    for d_boxes, d_scores, g_boxes in data:
        if len(d_boxes) == 0 or len(g_boxes) == 0:
            continue
        dist = np.linalg.norm(g_boxes[:, None, :2] - d_boxes[None, :, :2], axis=2)  # [G, D]
        ranked = np.where(dist < HEADING_MATCH_M, d_scores[None, :], -np.inf)  # [G, D]
        best = ranked.argmax(axis=1)  # [G]
        hit = np.isfinite(ranked[np.arange(len(g_boxes)), best])
        diff = d_boxes[best[hit], 6] - g_boxes[hit, 6]
        errors.append(np.abs(np.remainder(diff + np.pi, 2 * np.pi) - np.pi))
    return np.concatenate(errors) if errors else np.zeros(0)


def _heading_summary(errors: np.ndarray) -> dict:
    n = len(errors)
    return {
        "matched": n,
        "within_30deg": float((errors < HEADING_OK_RAD).mean()) if n else None,
        "flipped_150deg": float((errors > HEADING_FLIP_RAD).mean()) if n else None,
    }


def _none_if_nan(value: float) -> float | None:
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)


def _key(threshold: float) -> str:
    return f"{threshold:g}"


def _arrays(
    predictions: Sequence[Detections], frames: Sequence[Frame]
) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Per frame (det boxes, scores, labels) and (gt boxes, labels, points; 1 each when unknown) as numpy."""
    preds = [
        (
            np.asarray(p.boxes, np.float64).reshape(-1, 7),
            np.asarray(p.scores, np.float64),
            np.asarray(p.labels, np.int64),
        )
        for p in predictions
    ]
    gts = []
    for f in frames:
        g_boxes = np.asarray(f.boxes, np.float64).reshape(-1, 7)
        g_labels = np.asarray(f.labels, np.int64).reshape(-1)
        g_points = (
            np.asarray(f.num_points, np.int64)
            if f.num_points is not None
            else np.ones(len(g_boxes), np.int64)
        )
        gts.append((g_boxes, g_labels, g_points))
    return preds, gts


def _class_data(preds: list, gts: list, c: int) -> tuple[list, list, list]:
    """One class's per-frame inputs of _iou_ap, _av2_center_ap and heading_errors (label -1 GT ignored)."""
    iou_data, center_data, heading_data = [], [], []
    for (d_boxes, d_scores, d_labels), (g_boxes, g_labels, g_points) in zip(preds, gts, strict=True):
        d_sel = d_labels == c
        g_sel = (g_labels == c) | (g_labels < 0)
        iou_data.append(
            (
                d_boxes[d_sel],
                d_scores[d_sel],
                np.zeros(int(d_sel.sum()), bool),
                g_boxes[g_sel],
                g_labels[g_sel] < 0,
            )
        )
        center_data.append((d_boxes[d_sel], d_scores[d_sel], g_boxes[g_labels == c], g_points[g_labels == c]))
        g_seen = (g_labels == c) & (g_points > 0)
        heading_data.append((d_boxes[d_sel], d_scores[d_sel], g_boxes[g_seen]))
    return iou_data, center_data, heading_data


def evaluate(
    predictions: Sequence[Detections],
    frames: Sequence[Frame],
    class_names: Sequence[str] = CLASS_NAMES,
) -> dict:
    """Evaluate detections against labelled frames (all boxes in the same frame, gravity-centre format).

    predictions[i] belongs to frames[i]; their labels index ``class_names``. Returns
    ``{"num_frames", "classes": {name: {"ap_3d": {"0.25", "0.5", "0.7"}, "ap_bev": {...}, "ap_center",
    "num_gt"}}, "length_breakdown": {"[0,4)", "[4,8)", "[8,12)", "[12,inf)"}}`` with None for undefined APs.
    """
    if len(predictions) != len(frames):
        raise ValueError(f"{len(predictions)} predictions for {len(frames)} frames")
    class_names = tuple(class_names)
    preds, gts = _arrays(predictions, frames)

    classes: dict[str, dict] = {}
    for c, name in enumerate(class_names):
        iou_data, center_data, heading_data = _class_data(preds, gts, c)
        num_gt = sum(int((g_labels == c).sum()) for _, g_labels, _ in gts)
        ap3d = _iou_ap(iou_data, "3d", IOU_THRESHOLDS)
        apbev = _iou_ap(iou_data, "bev", IOU_THRESHOLDS)
        classes[name] = {
            "ap_3d": {_key(t): _none_if_nan(ap3d[t]) for t in IOU_THRESHOLDS},
            "ap_bev": {_key(t): _none_if_nan(apbev[t]) for t in IOU_THRESHOLDS},
            "ap_center": _none_if_nan(_av2_center_ap(center_data)),
            "num_gt": num_gt,
            "heading": _heading_summary(heading_errors(heading_data)),
        }

    vehicle_ids = np.array([i for i, n in enumerate(class_names) if n in VEHICLE_CLASSES], np.int64)
    breakdown: dict[str, float | None] = {}
    for lo, hi in LENGTH_BINS:
        data = []
        for (d_boxes, d_scores, d_labels), (g_boxes, g_labels, _) in zip(preds, gts, strict=True):
            d_sel = np.isin(d_labels, vehicle_ids)
            g_vehicle = np.isin(g_labels, vehicle_ids)
            g_sel = g_vehicle | (g_labels < 0)
            g_len = g_boxes[g_sel, 3]
            g_in_bin = g_vehicle[g_sel] & (g_len >= lo) & (g_len < hi)
            d_len = d_boxes[d_sel, 3]
            d_ignorable = ~((d_len >= lo) & (d_len < hi))
            data.append((d_boxes[d_sel], d_scores[d_sel], d_ignorable, g_boxes[g_sel], ~g_in_bin))
        ap = _iou_ap(data, "3d", (BREAKDOWN_IOU,))[BREAKDOWN_IOU]
        label = f"[{lo:g},{hi:g})" if math.isfinite(hi) else f"[{lo:g},inf)"
        breakdown[label] = _none_if_nan(ap)
    return {"num_frames": len(frames), "classes": classes, "length_breakdown": breakdown}


# ---------------------------------------------------------------------------------------------------
# Paired bootstrap over frames: how much of a difference between checkpoints is the test set's draw

#: The headline simulated AP of each class (the acceptance targets' definition): 3D AP at IoU 0.5 for
#: vehicles, at 0.25 for pedestrians and cyclists.
HEADLINE_IOU: dict[str, float] = {"car": 0.5, "truck": 0.5, "bus": 0.5, "pedestrian": 0.25, "cyclist": 0.25}


def _weighted_voc_ap(tp: np.ndarray, weight: np.ndarray, num_gt: float) -> float:
    """voc_ap of score-sorted detections where detection i counts weight[i] times (copies adjacent)."""
    keep = weight > 0
    tp, weight = tp[keep], weight[keep].astype(np.float64)
    if num_gt == 0 or len(tp) == 0:
        return math.nan if num_gt == 0 else 0.0
    # the copies of one detection are consecutive points of the curve; only the last one's precision and
    # recall matter for the envelope's area, as the earlier copies lie on the same horizontal or vertical run
    return _envelope_area(np.cumsum(np.where(tp, weight, 0.0)), np.cumsum(np.where(tp, 0.0, weight)), num_gt)


def _flat_outcomes(iou_data: list, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One class's matches at one IoU, score-sorted over all frames: (frame [D], tp [D]) of the counted
    detections, and the number of non-ignored GT per frame [F]."""
    frame_ids, scores, tps = [], [], []
    num_gt = np.zeros(len(iou_data), np.int64)
    for f, (d_boxes, d_scores, d_ign, g_boxes, g_ign) in enumerate(iou_data):
        num_gt[f] = int((~g_ign).sum())
        if len(d_boxes) == 0:
            continue
        o = _greedy_match(_pairwise(d_boxes, g_boxes, "3d"), d_scores, g_ign, d_ign, threshold)
        frame_ids.append(np.full(int(o.counted.sum()), f, np.int64))
        scores.append(o.scores[o.counted])
        tps.append(o.tp[o.counted])
    if not scores:
        return np.zeros(0, np.int64), np.zeros(0, bool), num_gt
    order = np.argsort(-np.concatenate(scores), kind="stable")
    return np.concatenate(frame_ids)[order], np.concatenate(tps)[order], num_gt


def paired_bootstrap(
    predictions: Sequence[Sequence[Detections]],
    frames: Sequence[Frame],
    class_names: Sequence[str] = CLASS_NAMES,
    samples: int = 1000,
    seed: int = 0,
    iou: dict[str, float] | None = None,
    heading_class: str = "car",
) -> dict:
    """Paired bootstrap over frames of each class's headline 3D AP (and heading_class's share within 30 deg)
    for several models evaluated on the same frames.

    predictions[m][i] is model m's detections on frames[i]. Every resample draws len(frames) frames with
    replacement, the same draw for every model, and recomputes each model's AP on it (a frame drawn k times
    counts k times: its detections and its GT). Returns ``{"samples", "num_frames", "classes": {name: {"iou",
    "num_gt", "ap": [m], "std": [m], "diff": [m] (vs model 0: {"mean", "lo", "hi", "below"})}}, "heading":
    {...same, of the share}}``: lo / hi the 5th / 95th percentile of model m minus model 0, below the share of
    resamples where model m is lower. Model 0's own diff is all zeros. APs in [0, 1], None when undefined.
    """
    if not predictions:
        raise ValueError("paired_bootstrap needs at least one model's predictions")
    for p in predictions:
        if len(p) != len(frames):
            raise ValueError(f"{len(p)} predictions for {len(frames)} frames")
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    iou = dict(HEADLINE_IOU if iou is None else iou)
    class_names = tuple(class_names)
    num_frames = len(frames)
    rng = np.random.default_rng(seed)
    weights = np.stack(
        [np.bincount(rng.integers(0, num_frames, num_frames), minlength=num_frames) for _ in range(samples)]
    )  # fmt: skip  [S, F]
    per_model = [_arrays(p, frames) for p in predictions]

    def summarise(values: np.ndarray, full: list[float]) -> dict:  # values [M, S]
        diff = values - values[:1]
        ok = ~np.isnan(diff).any(axis=0)
        out: dict = {"ap": [_none_if_nan(v) for v in full]}
        if not ok.any():
            out.update(std=[None] * len(full), diff=[None] * len(full))
            return out
        v, d = values[:, ok], diff[:, ok]
        out["std"] = [float(x) for x in v.std(axis=1, ddof=1)] if v.shape[1] > 1 else [0.0] * len(full)
        out["diff"] = [
            {"mean": float(x.mean()), "lo": float(np.percentile(x, 5)), "hi": float(np.percentile(x, 95)),
             "below": float((x < 0).mean())}
            for x in d
        ]  # fmt: skip
        return out

    classes: dict[str, dict] = {}
    for c, name in enumerate(class_names):
        if name not in iou:
            continue
        t = iou[name]
        values = np.zeros((len(predictions), samples))
        full = []
        for m, (preds, gts) in enumerate(per_model):
            frame_ids, tp, num_gt = _flat_outcomes(_class_data(preds, gts, c)[0], t)
            full.append(_weighted_voc_ap(tp, np.ones(len(tp), np.int64), int(num_gt.sum())))
            for s in range(samples):
                w = weights[s]
                values[m, s] = _weighted_voc_ap(tp, w[frame_ids], float((w * num_gt).sum()))
        classes[name] = {"iou": t, "num_gt": int(num_gt.sum()), **summarise(values, full)}

    heading: dict = {"class": heading_class}
    if heading_class in class_names:
        c = class_names.index(heading_class)
        values = np.zeros((len(predictions), samples))
        full = []
        for m, (preds, gts) in enumerate(per_model):
            per_frame = [heading_errors([h]) for h in _class_data(preds, gts, c)[2]]
            hit = np.array([(e < HEADING_OK_RAD).sum() for e in per_frame], np.float64)
            matched = np.array([len(e) for e in per_frame], np.float64)
            full.append(float(hit.sum() / matched.sum()) if matched.sum() else math.nan)
            den = weights @ matched
            values[m] = np.where(den > 0, (weights @ hit) / np.maximum(den, 1), np.nan)
        heading.update(summarise(values, full))
    return {"samples": samples, "num_frames": num_frames, "classes": classes, "heading": heading}


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def format_table(result: dict) -> str:
    """Markdown tables (AP in %) of an ``evaluate`` result: one row per class, then the length breakdown."""
    thr = [_key(t) for t in IOU_THRESHOLDS]
    header = ["class", "num_gt"] + [f"3D@{t}" for t in thr] + [f"BEV@{t}" for t in thr]
    header += ["center (AV2)", "heading <30deg", "flipped >150deg"]
    lines = [
        f"Evaluated frames: {result['num_frames']}",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * len(header)) + "|",
    ]
    for name, entry in result["classes"].items():
        row = [name, str(entry["num_gt"])]
        row += [_fmt(entry["ap_3d"][t]) for t in thr] + [_fmt(entry["ap_bev"][t]) for t in thr]
        row.append(_fmt(entry["ap_center"]))
        heading = entry.get("heading") or {}
        row += [_fmt(heading.get("within_30deg")), _fmt(heading.get("flipped_150deg"))]
        lines.append("| " + " | ".join(row) + " |")
    bins = list(result["length_breakdown"])
    lines += [
        "",
        f"Vehicle 3D AP@{BREAKDOWN_IOU:g} by GT length (m)",
        "",
        "| " + " | ".join(bins) + " |",
        "|" + "|".join(["---"] * len(bins)) + "|",
        "| " + " | ".join(_fmt(result["length_breakdown"][b]) for b in bins) + " |",
    ]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------
# Real scans: centre-distance AP per class group, false positives per frame, stability


#: Class groups of the real-scan evaluation and the fewest points a labelled object needs to count.
REAL_GROUPS: dict[str, tuple[tuple[str, ...], int]] = {
    "vehicle": (VEHICLE_CLASSES, 20),
    "pedestrian": (("pedestrian",), 10),
    "cyclist": (("cyclist",), 10),
}
#: Real-scan evaluation geometry (metres): the match radius, the range, the false-positive clearance.
REAL_MATCH_M = 1.0
REAL_RANGE_M = 60.0
REAL_FP_CLEARANCE_M = 2.0
#: KITTI labels the front camera's view only: detections outside +-40 degrees of +x are not judged.
KITTI_HALF_FOV_DEG = 40.0


def labelled_region(frame: Frame, boxes: np.ndarray) -> np.ndarray:
    """[D] bool: which boxes lie where the frame's labels are complete enough to judge a detection.

    Everywhere within REAL_RANGE_M (BEV, from the canonical origin), except KITTI (names ``kitti/...``),
    whose labels cover the front camera's field of view only (+-KITTI_HALF_FOV_DEG about +x).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    inside = np.hypot(boxes[:, 0], boxes[:, 1]) <= REAL_RANGE_M
    if frame.name.startswith("kitti/"):
        inside &= np.abs(np.degrees(np.arctan2(boxes[:, 1], boxes[:, 0]))) <= KITTI_HALF_FOV_DEG
    return inside


def evaluate_real(
    predictions: Sequence[Detections],
    frames: Sequence[Frame],
    class_names: Sequence[str] = CLASS_NAMES,
    score_thresh: float = 0.3,
) -> dict:
    """Real-scan metrics: centre-distance AP per class group and false positives per frame.

    - A labelled object counts when its class is in the group, its BEV centre is within REAL_RANGE_M and
      inside the labelled region, and it holds at least the group's point count (REAL_GROUPS). Labelled
      objects of the group that fail these, and labels the detector does not know (label -1), are ignored.
    - AP per group: detections of the group's classes inside the labelled region, in descending score
      over all frames, are matched greedily within their frame to the nearest unmatched labelled object
      of the group within REAL_MATCH_M (BEV centre distance; the class inside a group does not matter).
      A match to a counted object is a TP, a match to an ignored one (or an unmatched detection within
      REAL_MATCH_M of a label -1) is ignored, anything else is an FP. VOC all-point AP.
    - False positives per frame: detections with score >= score_thresh inside the labelled region that
      lie more than REAL_FP_CLEARANCE_M (BEV) from every label of any class, ignored ones included. Real
      labels cover objects near the road only, so a box far from every label is counted even when it is
      a real, unlabelled object: the count is an upper bound.
    - ``found``: counted objects matched by a detection with score >= score_thresh.
    """
    if len(predictions) != len(frames):
        raise ValueError(f"{len(predictions)} predictions for {len(frames)} frames")
    names = tuple(class_names)
    groups: dict[str, dict] = {}
    for group, (members, min_points) in REAL_GROUPS.items():
        member_ids = [names.index(m) for m in members if m in names]
        outcomes, num_gt, found = [], 0, 0
        for det, frame in zip(predictions, frames, strict=True):
            g_boxes = np.asarray(frame.boxes, np.float64).reshape(-1, 7)
            g_labels = np.asarray(frame.labels, np.int64)
            g_points = (
                np.asarray(frame.num_points, np.int64)
                if frame.num_points is not None
                else np.full(len(g_boxes), 1 << 30)
            )
            in_group = np.isin(g_labels, member_ids)
            counted = in_group & (g_points >= min_points) & labelled_region(frame, g_boxes)
            ignored = (in_group & ~counted) | (g_labels < 0)
            gt = in_group | (g_labels < 0)
            num_gt += int(counted.sum())
            d_sel = np.isin(det.labels, member_ids) & labelled_region(frame, det.boxes)
            d_boxes = np.asarray(det.boxes, np.float64)[d_sel]
            d_scores = np.asarray(det.scores, np.float64)[d_sel]
            if len(d_boxes) and gt.any():
                dist = np.linalg.norm(d_boxes[:, None, :2] - g_boxes[None, gt, :2], axis=2)  # [D, G]
                closeness = np.where(dist <= REAL_MATCH_M, REAL_MATCH_M + 1.0 - dist, -1.0)
            else:
                closeness = np.full((len(d_boxes), int(gt.sum())), -1.0)
            outcome = _greedy_match(closeness, d_scores, ignored[gt], np.zeros(len(d_boxes), bool), 0.0)
            found += int((outcome.tp & (d_scores >= score_thresh)).sum())
            outcomes.append(outcome)
        ap = _ap_from_outcomes(outcomes, num_gt)
        groups[group] = {"ap": _none_if_nan(ap), "num_gt": num_gt, "found": found}
    false_pos = []
    for det, frame in zip(predictions, frames, strict=True):
        conf = np.asarray(det.boxes, np.float64)[np.asarray(det.scores) >= score_thresh]
        conf = conf[labelled_region(frame, conf)]
        g_boxes = np.asarray(frame.boxes, np.float64).reshape(-1, 7)
        if len(conf) and len(g_boxes):
            near = np.linalg.norm(conf[:, None, :2] - g_boxes[None, :, :2], axis=2).min(axis=1)
            false_pos.append(int((near > REAL_FP_CLEARANCE_M).sum()))
        else:
            false_pos.append(len(conf))
    return {
        "num_frames": len(frames),
        "score_thresh": score_thresh,
        "groups": groups,
        "fp_per_frame": float(np.mean(false_pos)) if false_pos else 0.0,
        "fp_per_frame_max": int(max(false_pos, default=0)),
    }


#: The stability block's input changes: name -> (dx, dy, dz) metres added to every point.
STABILITY_MOTIONS: dict[str, tuple[float, float, float]] = {
    "lift_1cm": (0.0, 0.0, 0.01),
    "shift_4cm": (0.04, 0.0, 0.0),
    "shift_4.8m": (4.8, 0.0, 0.0),
}
#: A box is kept when the moved cloud gives a box whose 3D centre (moved back) is within this distance.
STABILITY_KEEP_M = 0.2


def kept_boxes(a: Detections, b: Detections, score_thresh: float) -> tuple[int, int]:
    """(boxes of a with a box of b within STABILITY_KEEP_M (3D centre), boxes of a), both at score >=
    score_thresh; any class."""
    boxes_a = np.asarray(a.boxes)[np.asarray(a.scores) >= score_thresh]
    boxes_b = np.asarray(b.boxes)[np.asarray(b.scores) >= score_thresh]
    if len(boxes_a) == 0 or len(boxes_b) == 0:
        return 0, len(boxes_a)
    dist = np.linalg.norm(boxes_a[:, None, :3] - boxes_b[None, :, :3], axis=2).min(axis=1)
    return int((dist <= STABILITY_KEEP_M).sum()), len(boxes_a)


def lost_reasons(a: Detections, b: Detections, score_thresh: float) -> dict[str, int]:
    """Why confident boxes of a have no confident box of b within STABILITY_KEEP_M: "below_score" (b has a
    box there, under score_thresh), "moved" (b's nearest box of any score is STABILITY_KEEP_M to 1 m away)
    or "vanished" (none within 1 m)."""
    conf_a = np.asarray(a.scores) >= score_thresh
    boxes_a = np.asarray(a.boxes)[conf_a]
    out = {"below_score": 0, "moved": 0, "vanished": 0}
    if len(boxes_a) == 0:
        return out
    boxes_b, scores_b = np.asarray(b.boxes), np.asarray(b.scores)
    if len(boxes_b) == 0:
        out["vanished"] = len(boxes_a)
        return out
    dist = np.linalg.norm(boxes_a[:, None, :3] - boxes_b[None, :, :3], axis=2)  # [A, B]
    confident = scores_b >= score_thresh
    for row in dist:
        if confident.any() and row[confident].min() <= STABILITY_KEEP_M:
            continue
        if row.min() <= STABILITY_KEEP_M:
            out["below_score"] += 1
        elif row.min() <= 1.0:
            out["moved"] += 1
        else:
            out["vanished"] += 1
    return out


def stability(
    predict,
    frames: Sequence[Frame],
    base: Sequence[Detections],
    score_thresh: float,
    motions: dict[str, tuple[float, float, float]] | None = None,
) -> dict:
    """Share of confident boxes kept after each change of the cloud in motions (default STABILITY_MOTIONS),
    and why the others were lost (lost_reasons, summed over frames).

    predict: a list of point arrays -> a list of Detections (a Detector's predict); base: its output on the
    unchanged frames. Each moved cloud's boxes are moved back before they are compared.
    """
    out: dict[str, dict] = {}
    for name, (dx, dy, dz) in (STABILITY_MOTIONS if motions is None else motions).items():
        kept, total, worst = 0, 0, 1.0
        lost = {"below_score": 0, "moved": 0, "vanished": 0}
        for frame, ref in zip(frames, base, strict=True):
            pts = np.array(frame.points, copy=True)
            pts[:, :3] += np.asarray((dx, dy, dz), pts.dtype)
            moved = predict([pts])[0]
            back = Detections(
                moved.boxes - np.asarray((dx, dy, dz, 0, 0, 0, 0), moved.boxes.dtype),
                moved.scores,
                moved.labels,
            )
            k, n = kept_boxes(ref, back, score_thresh)
            kept, total = kept + k, total + n
            if n:
                worst = min(worst, k / n)
            for reason, count in lost_reasons(ref, back, score_thresh).items():
                lost[reason] += count
        out[name] = {
            "kept": kept,
            "boxes": total,
            "share": kept / total if total else None,
            "worst_frame": worst,
            "lost": lost,
        }
    return out


def format_real_table(result: dict) -> str:
    """Markdown table of an ``evaluate_real`` result (and its ``stability`` block when present)."""
    groups = result["groups"]
    header = [f"{g} AP (found/n)" for g in groups] + [f"FP/frame (score >= {result['score_thresh']:g})"]
    stab = result.get("stability") or {}
    header += [f"kept {name}" for name in stab]
    row = [f"{_fmt(e['ap'])} ({e['found']}/{e['num_gt']})" for e in groups.values()]
    row.append(f"{result['fp_per_frame']:.2f}")
    row += ["-" if e["share"] is None else f"{100 * e['share']:.1f}%" for e in stab.values()]
    return (
        "\n".join(
            [
                f"Real frames: {result['num_frames']} (centre AP at {REAL_MATCH_M:g} m within {REAL_RANGE_M:g} m, in %)",
                "",
                "| " + " | ".join(header) + " |",
                "|" + "|".join(["---"] * len(header)) + "|",
                "| " + " | ".join(row) + " |",
            ]
        )
        + "\n"
    )
