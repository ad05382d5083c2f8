"""Library functions behind the `fsd` CLI: train, eval, detect."""

from __future__ import annotations

import json
import time


def run_train(args):
    """`fsd train`: train a preset on simulated data; returns the final checkpoint path."""
    from fsd.config import PRESETS
    from fsd.data.sources import SimTrainSource
    from fsd.train import TrainConfig, train

    if args.data != "sim":
        raise SystemExit(f"--data {args.data!r}: only 'sim' training data is supported")
    cfg = PRESETS[args.preset]
    step_offset = 0
    if getattr(args, "init", None):
        import torch

        from fsd.config import config_from_dict

        init = torch.load(args.init, map_location="cpu", weights_only=False)
        if "dense" in init:
            raise SystemExit("--init: fine-tuning the dense counterpart is not supported")
        cfg = config_from_dict(init["config"])  # the init checkpoint's architecture, not the preset's
        step_offset = int(init.get("total_steps", init.get("step", 0)))
    factory = None
    if args.variant == "dense":
        from fsd.model.dense import DENSE_PRESETS, DenseDetector, with_range

        cfg = with_range(cfg, args.dense_range)
        dense_cfg = DENSE_PRESETS[args.preset if args.preset in DENSE_PRESETS else "cpu"]
        factory = lambda c: DenseDetector(c, dense_cfg)  # noqa: E731
    elif args.variant:
        cfg = cfg.with_variant(args.variant)
    tcfg = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        num_frames=args.num_frames,
        ckpt_every=args.ckpt_every,
        augment=not args.no_augment,
        init=getattr(args, "init", None),
        step_offset=step_offset,
        extra={"preset": args.preset, "variant": args.variant or cfg.variant},
    )
    source = SimTrainSource(args.num_frames, augment=tcfg.augment)
    return train(
        cfg,
        source,
        args.out,
        tcfg,
        device=args.device,
        resume=not args.no_resume,
        preset_name=args.preset,
        model_factory=factory,
    )


def predict_frames(detector, frames, batch_size: int = 4):
    """Detections for frames (canonical frame), in batches."""
    out = []
    for i in range(0, len(frames), batch_size):
        out += detector.predict([f.points for f in frames[i : i + batch_size]])
    return out


def run_eval(
    checkpoint: str,
    data: str,
    frames: int | None,
    device: str = "cpu",
    batch_size: int = 4,
    variant: str | None = None,
):
    """`fsd eval`: metrics dict and a Markdown table. variant="nogc" skips group correction at inference."""
    from fsd.data.sources import eval_frames
    from fsd.detector import load_detector
    from fsd.evaluate import evaluate, format_table

    detector = load_detector(checkpoint, device, **({"variant": variant} if variant else {}))
    test_frames = eval_frames(data, frames)
    t0 = time.time()
    preds = predict_frames(detector, test_frames, batch_size)
    result = evaluate(preds, test_frames, detector.class_names)
    result["checkpoint"] = checkpoint
    result["data"] = data
    result["variant"] = detector.cfg.variant
    result["seconds"] = round(time.time() - t0, 1)
    return result, format_table(result)


#: Formats whose files carry no mounting: `fsd detect` estimates it from the cloud unless told not to.
UNMOUNTED_FORMATS = ("pcd", "npy", "bin")


def run_detect(args) -> str:
    """`fsd detect`: boxes of one file, in the file's own frame, as a table or JSON.

    For formats without a known mounting (UNMOUNTED_FORMATS) the ground plane and height are estimated
    from the cloud (``fsd.data.calibrate``) unless ``args.no_calibrate``; a failed estimate warns on
    stderr and keeps the file's frame.
    """
    import sys

    from fsd.data.calibrate import calibrate_frame
    from fsd.data.readers import infer_format, read_frame
    from fsd.detector import load_detector

    fmt = args.format or infer_format(args.input)
    frame = read_frame(args.input, fmt)
    mount = None
    if fmt in UNMOUNTED_FORMATS and not getattr(args, "no_calibrate", False):
        frame, mount = calibrate_frame(frame)
        if not mount.ok:
            print(f"warning: {args.input}: {mount.summary()} (--no-calibrate to skip)", file=sys.stderr)
    detector = load_detector(args.checkpoint, args.device)
    det = detector.predict([frame.points])[0]
    keep = det.scores >= args.score_thresh
    det = type(det)(det.boxes[keep], det.scores[keep], det.labels[keep], det.class_names)
    if args.png:
        from fsd.viz import render_bev

        gt = frame.boxes if len(frame.boxes) else None
        render_bev(args.png, frame.points, det.boxes, det.labels, det.scores, gt_boxes=gt)
    in_file = det.transformed(frame.sensor_from_canonical)
    rows = [
        {
            "label": name,
            "score": round(float(s), 4),
            **{k: round(float(v), 4) for k, v in zip(("x", "y", "z", "l", "w", "h", "yaw"), b, strict=True)},
        }
        for name, s, b in zip(in_file.names, in_file.scores, in_file.boxes, strict=True)
    ]
    if args.json:
        out: dict[str, object] = {"input": str(args.input), "model": detector.source, "detections": rows}
        if mount is not None:
            out["mount"] = mount_json(mount)
        return json.dumps(out, indent=2)
    lines = [f"{len(rows)} detections from {args.input} ({detector.source})"]
    if mount is not None:
        lines.append(mount.summary())
    lines += [
        f"{r['label']:<11} {r['score']:.3f}  x={r['x']:8.2f} y={r['y']:8.2f} z={r['z']:6.2f}  "
        f"l={r['l']:5.2f} w={r['w']:5.2f} h={r['h']:5.2f} yaw={r['yaw']:6.2f}"
        for r in rows
    ]
    return "\n".join(lines)


def mount_json(mount) -> dict:
    """A MountEstimate as JSON-ready values: degrees for angles, the applied transform row-major."""
    import math

    def num(v: float, nd: int):
        return None if not math.isfinite(v) else round(float(v), nd)

    return {
        "status": mount.status,
        "reason": mount.reason,
        "height_m": num(mount.height, 4),
        "roll_deg": num(math.degrees(mount.roll), 3),
        "pitch_deg": num(math.degrees(mount.pitch), 3),
        "intensity_scale": mount.intensity_scale,
        "confidence": round(mount.confidence, 3),
        "num_ground_points": mount.num_ground_points,
        "num_clouds": mount.num_clouds,
        "canonical_from_sensor": [[round(float(v), 6) for v in row] for row in mount.canonical_from_sensor],
    }
