"""Library functions behind the `fsd` CLI: train, eval, detect.

The modules that import torch (fsd.train, fsd.detector, fsd.evaluate, fsd.model, fsd.ops.hardware) are
imported inside the functions that use them: `fsd sample` and ``read_input`` (`fsd-service publish`) stay
torch-free.
"""

from __future__ import annotations

import glob
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from fsd import viz
from fsd.config import PRESETS, Precision, config_from_dict
from fsd.data.calibrate import calibrate_frame
from fsd.data.readers import infer_format, load_split, read_frame
from fsd.data.sources import AlternatingSimSource, MixedTrainSource, SimTrainSource, eval_frames
from fsd.errors import UserError
from fsd.sim import SimConfig
from fsd.sim.config import TWIN_LIDAR_MOUNTS, SensorStyle
from fsd.sim.simulate import simulate
from fsd.structures import CLASS_NAMES, score_thresholds


def _amount(token: str) -> float:
    """One world's amount of a simulator flag: a number >= 0."""
    value = float(token)
    if value < 0:
        raise ValueError(token)
    return value


def _twin(token: str) -> str:
    """One world's twin-lidar mount."""
    if token not in TWIN_LIDAR_MOUNTS:
        raise ValueError(token)
    return token


def _per_world(
    sim_cfgs: list, field: str, value: str | None, sim_name: str, parse=_amount, what="one amount >= 0"
):
    """sim_cfgs with SimConfig.<field> set from a flag's value: one value for every world, or one per world
    (comma-separated), each read by parse (which raises ValueError; `what` names what it accepts); None leaves
    them as they are."""
    if value is None:
        return sim_cfgs
    flag = "--" + field.replace("_", "-")
    try:
        values = [parse(v) for v in str(value).split(",")]
    except ValueError:
        raise SystemExit(f"{flag} {value!r}: expected {what}, or one per world") from None
    if len(values) == 1:
        values *= len(sim_cfgs)
    if len(values) != len(sim_cfgs):
        raise SystemExit(f"{flag} {value}: {what}, or one per world of --sim {sim_name} ({len(sim_cfgs)})")
    return [replace(c, **{field: v}) for c, v in zip(sim_cfgs, values, strict=True)]


def sim_worlds(sim_name: str) -> list[str]:
    """The simulated worlds of `fsd train --sim`: training, native, mixed (training,native) or a comma-separated
    list of training and native, each world taking an equal share of the simulated frames in turn."""
    names = [n.strip() for n in sim_name.split(",")]
    if names == ["mixed"]:
        return ["training", "native"]
    if any(n not in ("training", "native") for n in names):
        raise SystemExit(
            f"--sim {sim_name!r}: expected training, native, mixed or a comma-separated list of training and native"
        )
    return names


def run_train(args):
    """`fsd train`: train a preset on simulated data; returns the final checkpoint path."""
    from fsd.train import TrainConfig, train  # torch

    real_spec = None
    if args.data != "sim":
        kind, plus, real_spec = args.data.partition("+")
        if kind != "sim" or not plus or not real_spec or real_spec.startswith("sim"):
            raise SystemExit(
                f"--data {args.data!r}: expected 'sim' or 'sim+SPLIT' with a real split (e.g. sim+av1-train:DIR)"
            )
    real_share = getattr(args, "real_share", 0.5)
    if not 0.0 < real_share <= 1.0:
        raise SystemExit(f"--real-share {real_share}: must be in (0, 1]")
    trans_xy = getattr(args, "trans_xy", 0.0) or 0.0
    if trans_xy < 0:
        raise SystemExit(f"--trans-xy {trans_xy}: must be >= 0")
    cfg = PRESETS[args.preset]
    step_offset = 0
    if getattr(args, "init_modules", None) and not getattr(args, "init", None):
        raise SystemExit("--init-modules needs --init (the checkpoint to take those weights from)")
    variant = args.variant
    init_dense = None  # the dense counterpart's own config, when --init is a dense checkpoint
    if getattr(args, "init", None):
        from fsd.detector import read_checkpoint  # torch

        init = read_checkpoint(args.init)
        if "dense" in init:
            if variant not in (None, "dense"):
                raise SystemExit(
                    f"--init {args.init} is a dense checkpoint: --variant {variant} cannot start from it"
                )
            variant = "dense"
            init_dense = init["dense"]
        cfg = config_from_dict(init["config"])  # the init checkpoint's architecture, not the preset's
        step_offset = int(init.get("total_steps", init.get("step", 0)))
    factory = None
    if variant == "dense":
        from fsd.model.dense import DENSE_PRESETS, DenseConfig, DenseDetector, with_range  # torch

        if init_dense is not None:  # its grid and range as trained
            dense_cfg = DenseConfig(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in init_dense.items()}
            )
        else:
            cfg = with_range(cfg, args.dense_range)
            dense_cfg = DENSE_PRESETS[args.preset if args.preset in DENSE_PRESETS else "cpu"]
        factory = lambda c: DenseDetector(c, dense_cfg)  # noqa: E731
    elif variant:
        cfg = cfg.with_variant(variant)
    cfg = train_overrides(
        cfg,
        getattr(args, "stage2_direction", False),
        getattr(args, "flat_block", None),
        getattr(args, "seg_class_weight", None),
        getattr(args, "train_proposals", None),
        getattr(args, "gt_jitter_copies", None),
    )
    if variant == "dense":
        for flag in ("train_proposals", "gt_jitter_copies"):
            if getattr(args, flag, None) is not None:
                raise SystemExit(f"--{flag.replace('_', '-')}: the dense counterpart has no stage 2")
    consistency = getattr(args, "consistency", None)
    if consistency is not None:
        if consistency < 0:
            raise SystemExit(f"--consistency {consistency}: must be >= 0")
        if variant == "dense":
            raise SystemExit(
                "--consistency: the shift-consistency loss is FSD's (per-point scores and votes)"
            )
        cfg = replace(cfg, loss=replace(cfg.loss, consistency=consistency))
    pair_shift = getattr(args, "pair_shift", 0.2)
    if pair_shift <= 0:
        raise SystemExit(f"--pair-shift {pair_shift}: must be > 0")
    if cfg.loss.consistency > 0 and args.batch_size % 2:
        raise SystemExit(f"--consistency trains on pairs: --batch-size {args.batch_size} must be even")
    tilt_deg = getattr(args, "tilt_deg", 0.0) or 0.0
    if tilt_deg < 0:
        raise SystemExit(f"--tilt-deg {tilt_deg}: must be >= 0")
    sim_name = getattr(args, "sim", "training") or "training"
    world_names = sim_worlds(sim_name)
    clutter = getattr(args, "street_clutter", None)
    if clutter is not None and clutter < 0:
        raise SystemExit(f"--street-clutter {clutter}: must be >= 0")
    preset = {"training": SimConfig.training, "native": SimConfig.native}
    sim_cfgs = [preset[w]() for w in world_names]
    if clutter is not None:
        sim_cfgs = [replace(c, street_clutter=clutter) for c in sim_cfgs]
    clutter_used = [c.street_clutter for c in sim_cfgs]
    for flag in ("structure_detail", "street_trees", "pedestrian_variety", "vehicle_variety"):
        sim_cfgs = _per_world(sim_cfgs, flag, getattr(args, flag, None), sim_name)
    sim_cfgs = _per_world(
        sim_cfgs, "twin_lidar", getattr(args, "twin_lidar", None), sim_name, _twin, "stacked or inverted"
    )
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
        train_only=getattr(args, "train_only", None),
        init_modules=getattr(args, "init_modules", None),
        keep_checkpoints=getattr(args, "keep_checkpoints", False),
        pair_shift=pair_shift,
        extra={
            "preset": args.preset,
            "variant": variant or cfg.variant,
            "tilt_deg": tilt_deg,
            "sim": sim_name,
            "street_clutter": clutter_used[0] if len(clutter_used) == 1 else clutter_used,
            "structure_detail": [c.structure_detail for c in sim_cfgs],
            "street_trees": [c.street_trees for c in sim_cfgs],
            "pedestrian_variety": [c.pedestrian_variety for c in sim_cfgs],
            "vehicle_variety": [c.vehicle_variety for c in sim_cfgs],
            "twin_lidar": [c.twin_lidar for c in sim_cfgs],
            "data": args.data,
            "real_share": real_share if real_spec else 0.0,
            "trans_xy": trans_xy,
        },
    )
    sims = [
        SimTrainSource(
            args.num_frames,
            sim_cfg=c,
            augment=tcfg.augment,
            db_frames=200 // len(sim_cfgs),
            tilt_std=math.radians(tilt_deg),
            trans_xy=trans_xy,
        )
        for c in sim_cfgs
    ]
    source = sims[0] if len(sims) == 1 else AlternatingSimSource(*sims)
    if real_spec:
        try:
            real = load_split(real_spec)
        except (FileNotFoundError, ValueError) as exc:
            raise SystemExit(f"--data {args.data!r}: {exc}") from None
        source = MixedTrainSource(source, real, real_share, augment=tcfg.augment)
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


def train_overrides(
    cfg,
    stage2_direction: bool = False,
    flat_block: int | None = None,
    seg_class_weight: str | None = None,
    train_proposals: int | None = None,
    gt_jitter_copies: int | None = None,
):
    """The architecture `fsd train` builds: cfg with --stage2-direction, --flat-block, --seg-class-weight,
    --train-proposals and --gt-jitter-copies applied."""
    if stage2_direction:
        cfg = replace(cfg, correction=replace(cfg.correction, direction=True))
    if flat_block is not None:
        if flat_block < 0:
            raise SystemExit(f"--flat-block {flat_block}: must be >= 0")
        cfg = replace(cfg, encoder=replace(cfg.encoder, flat_block=flat_block))
    if seg_class_weight:
        try:
            weights = tuple(float(v) for v in seg_class_weight.split(","))
            cfg = replace(cfg, head=replace(cfg.head, class_weight=weights))
        except ValueError as err:
            raise SystemExit(f"--seg-class-weight {seg_class_weight!r}: {err}") from err
    for flag, value, field, low in (
        ("--train-proposals", train_proposals, "train_proposals", 1),
        ("--gt-jitter-copies", gt_jitter_copies, "gt_jitter_copies", 0),
    ):
        if value is None:
            continue
        if value < low:
            raise SystemExit(f"{flag} {value}: must be >= {low}")
        cfg = replace(cfg, correction=replace(cfg.correction, **{field: value}))
    return cfg


def predict_frames(detector, frames, batch_size: int = 4):
    """Detections for frames (canonical frame), in batches."""
    out = []
    for i in range(0, len(frames), batch_size):
        out += detector.predict([f.points for f in frames[i : i + batch_size]])
    return out


def set_precision(model, precision: str) -> None:
    """Override a loaded FSD model's inference precision (fp32, bf16, auto); the dense model has none."""
    from fsd.model.fsd import FSD  # torch

    if isinstance(model, FSD):
        if precision not in ("fp32", "bf16", "auto"):
            raise ValueError(f"precision must be fp32, bf16 or auto, got {precision!r}")
        test = replace(model.cfg.test, precision=cast(Precision, precision))
        model.cfg = replace(model.cfg, test=test)


def run_eval(
    checkpoint: str,
    data: str,
    frames: int | None,
    device: str = "cpu",
    batch_size: int = 4,
    variant: str | None = None,
    precision: str | None = None,
    score_thresh: float | None = None,
    stability: bool = True,
):
    """`fsd eval`: metrics dict and a Markdown table. variant="nogc" skips group correction at inference;
    precision overrides the checkpoint's inference precision (fp32, bf16, auto).

    On real splits (any spec but sim:...) the result also has "real": fsd.evaluate.evaluate_real's
    centre-distance AP per class group and false positives per frame at score_thresh (default: the
    checkpoint's reporting threshold, InferenceConfig.report_thresh), with the stability block unless
    stability is False."""
    import torch

    from fsd.detector import load_detector  # torch, as every import here
    from fsd.evaluate import evaluate, evaluate_real, format_real_table, format_table
    from fsd.evaluate import stability as stability_block
    from fsd.model.fsd import FSD, resolved_precision
    from fsd.ops.hardware import machine_info

    overrides: dict[str, Any] = {"variant": variant} if variant else {}
    detector = load_detector(checkpoint, device, **overrides)
    if precision is not None:
        set_precision(detector.model, precision)
        detector.cfg = detector.model.cfg  # the precision reported below is the one that ran
    test_frames = eval_frames(data, frames)
    t0 = time.time()
    preds = predict_frames(detector, test_frames, batch_size)
    result = evaluate(preds, test_frames, detector.class_names)
    table = format_table(result)
    if not data.startswith("sim"):
        thresh = report_thresh(detector) if score_thresh is None else score_thresh
        real = evaluate_real(preds, test_frames, detector.class_names, thresh)
        if stability:
            real["stability"] = stability_block(detector.predict, test_frames, preds, thresh)
        result["real"] = real
        table = format_real_table(real) + "\n" + table
    result["checkpoint"] = checkpoint
    result["data"] = data
    result["variant"] = detector.cfg.variant
    if isinstance(detector.model, FSD):  # as run on this device: "bf16" or "fp32"
        result["precision"] = resolved_precision(detector.cfg.test.precision, torch.device(device))
    result["machine"] = machine_info(result.get("precision", "fp32"))
    result["seconds"] = round(time.time() - t0, 1)
    return result, table


def report_thresh(detector) -> float:
    """The score a detection needs to be reported by default (fsd detect, the service, real-scan FPs):
    the checkpoint's InferenceConfig.report_thresh; 0.3 for a model without one (the dense counterpart)."""
    test = getattr(getattr(detector, "cfg", None), "test", None)
    return float(getattr(test, "report_thresh", DEFAULT_REPORT_THRESH))


#: The reporting threshold of a model whose config has none (the dense counterpart, older checkpoints).
DEFAULT_REPORT_THRESH = 0.3


#: Formats whose files carry no mounting: `fsd detect` estimates it from the cloud unless told not to.
UNMOUNTED_FORMATS = ("pcd", "npy", "bin")


#: File name endings `fsd detect` picks up in a folder (the reader is then inferred per file).
POINT_SUFFIXES = (".bin", ".pcd", ".npy", ".feather", ".ply")


def _is_glob(spec: str) -> bool:
    return any(ch in spec for ch in "*?[")


def expand_inputs(specs: str | list[str]) -> tuple[list[Path], bool]:
    """The files named by `fsd detect --input` and whether this is a many-file run.

    Each spec is a file, a folder (its files ending in POINT_SUFFIXES, sorted, not recursive) or a glob
    (``scans/*.pcd``, ``**`` recursive; sorted). A run is many-file when it has several specs, or any is
    a folder or a glob, even one that matched a single file: the output shape depends on the command
    line, not on what it matched. A folder or glob that matches nothing is an error naming it.
    """
    specs = [specs] if isinstance(specs, str) else list(specs)
    files: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            found = sorted(
                f for f in path.iterdir() if f.is_file() and f.name.lower().endswith(POINT_SUFFIXES)
            )
            what = f"folder {spec} has no point files ({', '.join(POINT_SUFFIXES)})"
        elif _is_glob(spec) and not path.exists():
            found = sorted(Path(f) for f in glob.glob(spec, recursive=True) if Path(f).is_file())
            what = f"glob {spec!r} matches no file"
        elif not path.exists():
            raise FileNotFoundError(f"no such file or folder: {spec}")
        else:
            found, what = [path], ""
        if not found:
            raise FileNotFoundError(what)
        files += found
    many = len(specs) > 1 or any(Path(s).is_dir() or (_is_glob(s) and not Path(s).exists()) for s in specs)
    return files, many


def _output_names(files: list[Path]) -> list[str]:
    """One output file stem per input (its stem; ValueError if two inputs share one)."""
    stems = [f.name[: -len(".pcd.bin")] if f.name.endswith(".pcd.bin") else f.stem for f in files]
    seen: dict[str, Path] = {}
    for stem, f in zip(stems, files, strict=True):
        if stem in seen:
            raise ValueError(f"{seen[stem]} and {f} would write the same {stem}.json/.png; run them apart")
        seen[stem] = f
    return stems


def detect_files(args, emit) -> int:
    """`fsd detect` over one or many files: calls ``emit(text)`` once per file as soon as it is done.

    One file (``--input FILE``): a table, or with ``--json`` one indented JSON document; ``--png`` is
    the image path. Many files (see ``expand_inputs``): with ``--json`` a JSON Lines stream, one compact
    document per file in input order (the same keys as the one-file document); else one table per file;
    ``--png`` is then a folder that gets ``<stem>.png`` per file. ``--json-dir DIR`` also writes
    ``DIR/<stem>.json`` per file. In a many-file run a file that cannot be read or detected is reported
    on stderr (``error: FILE: reason``) and skipped. Returns the number of files that failed.

    Score thresholds (``args.score_thresh``: a value, a list in class order or ``class:value`` map; see
    ``fsd.structures.score_thresholds``) apply to the final detections. ``args.extent`` (metres, or
    None to fit the cloud) is the half-width of the PNG's view.
    """
    from fsd.detector import load_detector  # torch

    files, many = expand_inputs(args.input)
    try:
        stems = _output_names(files) if many else [files[0].stem]
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    png = getattr(args, "png", None)
    json_dir = getattr(args, "json_dir", None)
    detector = load_detector(args.checkpoint, args.device)
    spec = getattr(args, "score_thresh", None)
    if spec is None:
        thresholds = score_thresholds(report_thresh(detector), detector.class_names)
    else:
        try:
            thresholds = score_thresholds(spec, detector.class_names)
        except ValueError as exc:  # the user's spec: a bad number, a class the model does not have, ...
            raise UserError(f"--score-thresh {spec}: {exc}") from exc
    args.score_note = (
        f"score >= {report_thresh(detector):g}, the checkpoint's default (--score-thresh to change)"
        if spec is None
        else f"score >= {spec} (--score-thresh)"
    )
    failed = 0
    for path, stem in zip(files, stems, strict=True):
        png_path = (Path(png) / f"{stem}.png" if many else Path(png)) if png else None
        try:
            doc, text = _detect_one(args, detector, path, thresholds, png_path)
        except (OSError, ValueError) as exc:
            if not many:
                raise
            print(f"error: {path}: {exc}", file=sys.stderr)
            failed += 1
            continue
        if json_dir:
            Path(json_dir).mkdir(parents=True, exist_ok=True)
            (Path(json_dir) / f"{stem}.json").write_text(json.dumps(doc, indent=2) + "\n")
        if args.json:
            emit(json.dumps(doc, separators=(",", ":")) if many else json.dumps(doc, indent=2))
        else:
            emit(text + ("\n" if many else ""))
    return failed


def _detect_one(args, detector, path: Path, thresholds, png_path: Path | None) -> tuple[dict, str]:
    """One file through the detector: its JSON document and its table text."""
    frame = read_input(path, args.format)
    fmt = args.format or infer_format(path)
    mount = None
    if fmt in UNMOUNTED_FORMATS and not getattr(args, "no_calibrate", False):
        frame, mount = calibrate_frame(frame)
        if not mount.ok:
            print(f"warning: {path}: {mount.summary()} (--no-calibrate to skip)", file=sys.stderr)
    det = detector.predict([frame.points])[0].above(thresholds)
    if png_path is not None:
        gt = frame.boxes if len(frame.boxes) else None
        note = getattr(args, "score_note", None)  # in the PNG without its "(--score-thresh ...)" hint
        viz.render_bev(png_path, frame.points, det.boxes, det.labels, det.scores, gt_boxes=gt,
                   class_names=det.class_names, extent_m=getattr(args, "extent", None), title=path.name,
                   subtitle=note.split(" (")[0] if note else None)  # fmt: skip
    in_file = det.transformed(frame.sensor_from_canonical)
    rows = [
        {
            "label": name,
            "score": round(float(s), 4),
            **{k: round(float(v), 4) for k, v in zip(("x", "y", "z", "l", "w", "h", "yaw"), b, strict=True)},
        }
        for name, s, b in zip(in_file.names, in_file.scores, in_file.boxes, strict=True)
    ]
    doc: dict[str, object] = {"input": str(path), "model": detector.source, "detections": rows}
    doc["score_thresh"] = dict(zip(detector.class_names, (float(t) for t in thresholds), strict=True))
    if mount is not None:
        doc["mount"] = mount_json(mount)
    note = getattr(args, "score_note", None)
    lines = [f"{len(rows)} detections from {path} ({detector.source})" + (f", {note}" if note else "")]
    if mount is not None:
        lines.append(mount.summary())
    lines += [
        f"{r['label']:<11} {r['score']:.3f}  x={r['x']:8.2f} y={r['y']:8.2f} z={r['z']:6.2f}  "
        f"l={r['l']:5.2f} w={r['w']:5.2f} h={r['h']:5.2f} yaw={r['yaw']:6.2f}"
        for r in rows
    ]
    return doc, "\n".join(lines)


def read_input(path: str | Path, fmt: str | None = None):
    """A point file the user named, as a Frame (fsd.data.readers.read_frame); a file that is missing, of
    an unknown format or unreadable is a UserError naming it (the CLIs print one line)."""
    try:
        return read_frame(path, fmt)
    except FileNotFoundError as exc:
        raise UserError(str(exc)) from exc
    except (OSError, ValueError, EOFError) as exc:  # garbage bytes, a truncated file, a wrong --format
        text = str(exc)  # the readers' messages mostly name the file already
        raise UserError(text if str(path) in text else f"cannot read {path}: {text}") from exc


def run_detect(args) -> str:
    """`fsd detect` as one string (what ``detect_files`` emits, joined by newlines)."""
    out: list[str] = []
    detect_files(args, out.append)
    return "\n".join(out)


def mount_json(mount) -> dict:
    """A MountEstimate as JSON-ready values: degrees for angles, the applied transform row-major."""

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


def write_sample(out: str | Path, seed: int = 0, sensor: str = "hdl64") -> str:
    """`fsd sample`: one simulated scan (SimConfig.training() scene at native resolution, the given sensor style) as a
    float32 [N, 4] .bin in the sensor frame (z measured from the sensor, as a driver records it). Returns a
    summary of what was written and where its labelled objects are."""
    path = Path(out)
    if path.suffix != ".bin":
        raise UserError(f"--out {out}: the sample is written as a raw .bin (x, y, z, intensity float32)")
    if not path.parent.is_dir():
        raise UserError(f"--out {out}: no such folder {path.parent}")
    cfg = replace(SimConfig.training(), sensor=cast(SensorStyle, sensor), max_rays=None)
    sim = simulate(seed, cfg)
    height = float(sim.sensor.origin[2])
    points = sim.frame.points.copy()
    points[:, 2] -= height  # sensor frame: the ground lies `height` metres below the origin
    points.astype("<f4").tofile(path)
    counts = np.bincount(sim.frame.labels[sim.frame.labels >= 0], minlength=len(CLASS_NAMES))
    objects = ", ".join(f"{n} {name}" for name, n in zip(CLASS_NAMES, counts, strict=True) if n)
    return (
        f"wrote {path}: {len(points)} points of a simulated {sensor} scan {height:.2f} m above the ground "
        f"(seed {seed}; {objects} labelled). Try: fsd detect --input {path} --png bev.png"
    )
