"""`fsd` command line: train / eval / detect / bench. Thin: parse, then call one library function."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from fsd.errors import EXIT_USAGE, Parser, UserError, check_device, run_reporting

#: Help of the --checkpoint and --device options, the same in every subcommand that has them.
CHECKPOINT_HELP = "checkpoint file (.pt), or a preset name for its shipped weights (default: %(default)s)"
DEVICE_HELP = "torch device to run on: cpu, cuda, cuda:N or mps (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    import fsd

    parser = Parser(
        prog="fsd",
        description="Fully Sparse 3D Object Detection (FSD): train, evaluate and run a LiDAR detector. "
        "`fsd COMMAND --help` lists a command's options.",
        epilog="A user mistake (a missing file, a bad option value) prints one line and exits with status 2.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {fsd.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")

    tr = sub.add_parser("train", help="train a detector")
    tr.add_argument("--preset", default="cpu", help="model preset: cpu, paper, tiny")
    tr.add_argument("--variant", default=None, choices=["plain", "agg", "nogc", "full", "dense"])
    tr.add_argument("--dense-range", type=float, default=51.2, help="dense variant: BEV grid half-size, m")
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    tr.add_argument(
        "--data",
        default="sim",
        help="training data: sim, or sim+SPLIT to mix in a real labelled split (e.g. sim+av1-train:DIR)",
    )
    tr.add_argument(
        "--real-share",
        type=float,
        default=0.5,
        help="with sim+SPLIT: share of training frames drawn from SPLIT",
    )
    tr.add_argument(
        "--trans-xy", type=float, default=0.0, help="std (m) of the random x and y translation augmentation"
    )
    tr.add_argument("--steps", type=int, default=1000)
    tr.add_argument("--batch-size", type=int, default=2)
    tr.add_argument("--lr", type=float, default=2e-3)
    tr.add_argument("--num-frames", type=int, default=2000, help="size of the simulated training pool")
    tr.add_argument("--ckpt-every", type=int, default=200)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--no-augment", action="store_true")
    tr.add_argument("--no-resume", action="store_true")
    tr.add_argument(
        "--keep-checkpoints",
        action="store_true",
        help="also keep step_NNNNNN.pt weights at every checkpoint (to choose one on validation)",
    )
    tr.add_argument(
        "--init",
        help="fine-tune: start from this checkpoint's weights and architecture, FSD or the dense counterpart "
        "(new optimiser and LR schedule; a dense checkpoint keeps its own grid and range)",
    )
    tr.add_argument(
        "--train-only",
        default=None,
        help="train only these modules (comma-separated, e.g. correction.flip); the rest is frozen",
    )
    tr.add_argument(
        "--init-modules",
        default=None,
        help="with --init: load only the weights under these modules (comma-separated, e.g. "
        "vfe,encoder,seg_head); the others start fresh",
    )
    tr.add_argument(
        "--stage2-direction",
        action="store_true",
        help="add group correction's reversed-heading head (correction.direction); with --init it starts untrained",
    )
    tr.add_argument(
        "--flat-block",
        type=int,
        default=None,
        help="cut the encoder's flat attention groups per block of N x N windows (0: per sample); "
        "overrides the preset's or the --init checkpoint's value",
    )
    tr.add_argument(
        "--seg-class-weight",
        default=None,
        help="softmax segmentation: weight of each class's foreground points, comma-separated in class order "
        "(e.g. 1,1,1,3,3); overrides the preset's or the --init checkpoint's value",
    )
    tr.add_argument(
        "--train-proposals",
        type=int,
        default=None,
        help="stage 2 in training: at most this many stage-1 proposals per frame (CorrectionConfig."
        "train_proposals); overrides the preset's or the --init checkpoint's value",
    )
    tr.add_argument(
        "--gt-jitter-copies",
        type=int,
        default=None,
        help="stage 2 in training: jittered copies of each ground-truth box added to the proposals "
        "(CorrectionConfig.gt_jitter_copies); overrides the preset's or the --init checkpoint's value",
    )
    tr.add_argument(
        "--tilt-deg",
        type=float,
        default=0.0,
        help="augmentation: roll and pitch of each training cloud, N(0, this) degrees (default 0: off)",
    )
    tr.add_argument(
        "--sim",
        default="training",
        help="simulated training world: training (small frames: rays capped at 45k, 60 m, no street clutter), "
        "native (each sensor style at its native resolution, rays to 120 m, objects to 80 m, street clutter on, "
        "twin VLP-32C style; SimConfig.native), mixed (half of each, different scenes) or a comma-separated list "
        "of those two (e.g. training,training,native: a third each, so that the per-world flags can give two "
        "capped worlds different amounts). Default: training",
    )
    tr.add_argument(
        "--street-clutter",
        type=float,
        default=None,
        help="simulator: amount of extra street clutter in the training world (hedges, vegetation blobs, low "
        "walls, bins, cabinets, pillars; SimConfig.street_clutter; 0: off, 1: the trained amount; default: the "
        "--sim world's own, 0 for training and 1 for native; with mixed, each world keeps its own)",
    )
    tr.add_argument(
        "--structure-detail",
        default=None,
        help="simulator: structure detail in the training worlds (facades with recessed windows, shop fronts, "
        "arcades and balconies; glass that loses or passes returns on buildings and vehicles; porous tree "
        "crowns; mixed pixels at depth edges; SimConfig.structure_detail; 0: off, the default): one amount "
        "for every world, or one per world (with --sim mixed: training,native, e.g. 0,1)",
    )
    tr.add_argument(
        "--street-trees",
        default=None,
        help="simulator: rows of street trees along the sidewalks, porous crowns over them "
        "(SimConfig.street_trees; 0: off, the default; 1: one every 7-16 m per side): one amount for every "
        "world, or one per world (with --sim mixed: training,native)",
    )
    tr.add_argument(
        "--pedestrian-variety",
        default=None,
        help="simulator: children, carried bags and backpacks, groups of 2-4 pedestrians and people at the sidewalk's outer edge "
        "(SimConfig.pedestrian_variety; 0: off, the default; 1: about 2 groups and 2 people at the sidewalk's outer edge per "
        "frame): one amount for every world, or one per world",
    )
    tr.add_argument(
        "--vehicle-variety",
        default=None,
        help="simulator: medium trucks (5.5-8 m), vans and large SUVs, queues and rows of parked cars "
        "(SimConfig.vehicle_variety; 0: off, the default; 1: half the trucks medium, one car in six a van, a "
        "follower behind a vehicle with probability 0.25): one amount for every world, or one per world",
    )
    tr.add_argument(
        "--twin-lidar",
        default=None,
        help="simulator: how the twin VLP-32C style mounts its second sensor (SimConfig.twin_lidar): stacked "
        "(the default) or inverted (upside down, as Argoverse 1 and 2 mount it); one for every world, or one "
        "per world (with --sim mixed: training,native)",
    )
    tr.add_argument(
        "--consistency",
        type=float,
        default=None,
        help="weight of the shift-consistency loss (LossConfig.consistency): every second sample of a batch is "
        "the one before it moved a few cm in x/y, and each point's class probabilities and vote must not change "
        "(FSD only; default: the preset's or the --init checkpoint's, 0: off)",
    )
    tr.add_argument(
        "--pair-shift",
        type=float,
        default=0.2,
        help="with --consistency: the pair's shift, U(-this, this) metres in x and in y (default 0.2)",
    )
    tr.add_argument("--device", default="cpu", help=DEVICE_HELP)
    tr.add_argument("--out", required=True, help="run directory (checkpoints, log.csv)")

    ev = sub.add_parser("eval", help="evaluate a checkpoint")
    ev.add_argument("--checkpoint", default="cpu", help=CHECKPOINT_HELP)
    ev.add_argument(
        "--data",
        default="sim:test",
        help="sim:test, sim:val, kitti:DIR, av2:DIR, nuscenes:INFO_PKL, av1:DIR, av1-train:DIR, av1-val:DIR",
    )
    ev.add_argument(
        "--score-thresh",
        type=float,
        default=None,
        help="real splits: the score of a reported detection, for false positives and stability "
        "(default: the checkpoint's reporting threshold)",
    )
    ev.add_argument(
        "--no-stability", action="store_true", help="real splits: skip the stability block (3 more passes)"
    )
    ev.add_argument("--frames", type=int, default=None)
    ev.add_argument("--batch-size", type=int, default=4)
    ev.add_argument("--device", default="cpu", help=DEVICE_HELP)
    ev.add_argument("--json", default=None, help="write the metrics JSON here")
    ev.add_argument(
        "--variant", default=None, choices=["nogc"], help="inference-time ablation of a full checkpoint"
    )
    ev.add_argument(
        "--precision",
        choices=["fp32", "bf16", "auto"],
        default=None,
        help="inference precision of the feature stages (default: the checkpoint's; auto = bf16 where native)",
    )

    de = sub.add_parser(
        "detect",
        help="detect objects in point-cloud files",
        description="Exit status: 0 ok; 1 some files of a many-file run failed; 141 stdout closed early "
        "(| head): output stops quietly, as cat's would.",
    )
    de.add_argument(
        "--input",
        required=True,
        nargs="+",
        help="file(s), folder(s) (their .bin/.pcd/.npy/.feather files) or quoted glob(s) ('scans/*.pcd'); "
        "a folder, a glob or several inputs make a many-file run (--json: JSON Lines, one object per file)",
    )
    de.add_argument("--format", default=None, help="kitti, av2, nuscenes, pcd, npy, bin (default: infer)")
    de.add_argument("--checkpoint", default="cpu", help=CHECKPOINT_HELP)
    de.add_argument("--device", default="cpu", help=DEVICE_HELP)
    de.add_argument(
        "--score-thresh",
        default=None,
        help="minimum score: one value (0.3), one per class in class order (0.4,0.3,0.3,0.3,0.3) or "
        "class:value pairs (car:0.4,pedestrian:0.3; others 0, or a bare default: 0.2,car:0.4); "
        "default: the checkpoint's reporting threshold (0 shows every box)",
    )
    de.add_argument("--json", action="store_true", help="print JSON instead of a table")
    de.add_argument("--json-dir", default=None, help="also write <stem>.json per input file into this folder")
    de.add_argument(
        "--png", default=None, help="write a bird's-eye view here (many-file run: a folder, <stem>.png each)"
    )
    de.add_argument(
        "--extent", type=float, default=None, help="PNG view half-width in metres (default: fit the cloud)"
    )
    de.add_argument(
        "--no-calibrate",
        action="store_true",
        help="pcd/npy/bin: keep the file's frame instead of estimating the ground plane and sensor height",
    )

    sa = sub.add_parser(
        "sample",
        help="write a simulated LiDAR scan to try the other commands on",
        description="Writes one simulated scan as a raw float32 x, y, z, intensity .bin in the sensor's own "
        "frame (origin at the sensor, as a real driver records it) and prints where its labelled objects are.",
    )
    sa.add_argument("--out", required=True, help="the .bin file to write")
    sa.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    sa.add_argument(
        "--sensor",
        default="hdl64",
        choices=["vlp32", "hdl64", "os128", "hdl32", "vlp32x2"],
        help="sensor style (default hdl64)",
    )

    be = sub.add_parser("bench", help="latency and range benchmarks")
    bsub = be.add_subparsers(dest="bench", metavar="BENCHMARK", title="benchmarks")
    la = bsub.add_parser("latency", help="per-stage latency of one model on one cloud")
    la.add_argument("--preset", default="cpu")
    la.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint file (.pt) or preset name (default: --preset's shipped weights)",
    )
    la.add_argument(
        "--input",
        default=None,
        help="point-cloud file (default: the first AV2 sweep under $FSD_REAL_DATA, else a simulated frame)",
    )
    la.add_argument("--format", default=None)
    la.add_argument("--runs", type=int, default=10)
    la.add_argument("--warmup", type=int, default=2)
    la.add_argument("--device", default="cpu", help=DEVICE_HELP)
    la.add_argument("--threads", type=int, default=None)
    la.add_argument("--json", default=None)
    la.add_argument("--saturate", action="store_true", help="thresholds at 0: measure the cost at the caps")
    la.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="ROWS",
        help="also run torch.profiler over 3 forwards and keep its top ROWS operators by self CPU time",
    )
    la.add_argument(
        "--precision",
        choices=["fp32", "bf16", "auto"],
        default=None,
        help="inference precision of the feature stages (default: the checkpoint's; auto = bf16 where native)",
    )
    bsub.add_parser("range", help="FSD vs dense counterpart across perception ranges", add_help=False)
    return parser


# ------------------------------------------------------------------------------------------ fsd bench range
def build_bench_range_parser() -> argparse.ArgumentParser:
    """`fsd bench range` parses its own options (``_main`` dispatches it before the main parser)."""
    import fsd.bench.range as range_bench  # torch: only `fsd bench range` pays for it
    from fsd.bench.range import DENSE_PRESETS, SPARSITIES

    p = Parser(prog="fsd bench range", description=str(range_bench.__doc__).splitlines()[0])
    p.add_argument("--ranges", default="50,75,100,150,200", help="perception ranges R (|x|,|y| <= R), metres")
    p.add_argument(
        "--input",
        default=None,
        help="point file (default: the first AV2 sweep under $FSD_REAL_DATA when there is one)",
    )
    p.add_argument("--format", default=None, help="reader format of --input (default: inferred)")
    p.add_argument(
        "--sim-seeds",
        default=None,
        help="seeds of simulated 200 m scenes, comma-separated (default: none, or 0 when there is no real input)",
    )
    p.add_argument("--no-real", action="store_true", help="skip the real sweep (simulated scenes only)")
    p.add_argument("--runs", type=int, default=3, help="timed forwards per (model, range)")
    p.add_argument("--warmup", type=int, default=1, help="untimed forwards before timing")
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads on CPU (1: robust on a shared machine, where 2 OpenMP threads on 2 busy "
        "cores slow FSD's many small ops by up to 6x; 2 on an idle machine)",
    )
    p.add_argument(
        "--sparsity",
        default="none",
        help=f"comma-separated subset of {','.join(SPARSITIES)} (Table 4: all three)",
    )
    p.add_argument("--fsd", default="cpu", help="FSD preset (its shipped weights when present) or checkpoint")
    p.add_argument(
        "--fsd-fg-cap",
        type=int,
        default=None,
        help="foreground points per class when FSD has random weights (default: the preset's cap / classes)",
    )
    p.add_argument("--dense-preset", default="cpu", choices=sorted(DENSE_PRESETS))
    p.add_argument("--json", required=True, help="output JSON path")
    p.add_argument("--png", default=None, help="output plot path (latency and memory vs range)")
    return p


def bench_range_main(argv: list[str] | None = None) -> int:
    """`fsd bench range` (fsd.bench.range): parse, check, run, write the JSON (and PNG), print the table."""
    from fsd.bench.range import SPARSITIES, format_table, load_inputs, plot, run_benchmark
    from fsd.ops.hardware import machine_info

    args = build_bench_range_parser().parse_args(argv)
    try:
        ranges = [float(r) for r in args.ranges.split(",") if r.strip()]
        seeds = [int(s) for s in (args.sim_seeds or "").split(",") if s.strip()]
    except ValueError as exc:
        print(f"fsd bench range: --ranges / --sim-seeds: {exc}", file=sys.stderr)
        return 2
    sparsities = [s.strip() for s in args.sparsity.split(",") if s.strip()]
    bad = [s for s in sparsities if s not in SPARSITIES]
    if bad or not ranges:
        print(
            f"fsd bench range: --sparsity must be a subset of {SPARSITIES} (got {bad}); --ranges must not be empty",
            file=sys.stderr,
        )
        return 2
    try:
        inputs = load_inputs(args.input, args.format, seeds, real=not args.no_real)
        if args.sim_seeds is None and not inputs:
            inputs = load_inputs(None, None, [0], real=False)
    except (FileNotFoundError, ValueError) as exc:
        print(f"fsd bench range: {exc}", file=sys.stderr)
        return 2
    if not inputs:
        print(
            "fsd bench range: no input (no --input, no AV2 sweep under $FSD_REAL_DATA, --sim-seeds empty)",
            file=sys.stderr,
        )
        return 2
    report = run_benchmark(inputs, ranges, sparsities, args)
    report["command"] = " ".join(["fsd bench range", *(sys.argv[1:] if argv is None else argv)])
    report["machine"] = machine_info()
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))
    print(format_table(report))
    if args.png:
        plot(report, args.png)
    print(f"wrote {args.json}" + (f" and {args.png}" if args.png else "") + f" in {report['wall_s']:.0f} s")
    return 0


#: Exit status when stdout is closed before we are done (``fsd detect ... | head``): 128 + SIGPIPE, what
#: the shell reports for a tool that SIGPIPE ended.
EXIT_BROKEN_PIPE = 141


def main(argv: list[str] | None = None) -> int:
    """Run one command. A user mistake (fsd.errors) prints one line, ``fsd COMMAND: message``, and gives
    status 2; a reader that closes stdout early ends it quietly with EXIT_BROKEN_PIPE."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        rc = run_reporting(_prog(argv), lambda: _main(argv))
        sys.stdout.flush()
    except BrokenPipeError:
        # the standard way (Python docs, "Note on SIGPIPE"): point stdout at devnull so the interpreter's
        # flush at exit does not raise again, and stop without a traceback
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    return rc


def _prog(argv: list[str]) -> str:
    """``fsd`` and the (sub)command words of argv: the prefix of a user mistake's line."""
    words = [a for a in argv[:2] if not a.startswith("-")]
    if words[:1] != ["bench"]:
        words = words[:1]
    return " ".join(["fsd", *words])


def _main(argv: list[str]) -> int:
    if argv[:2] == ["bench", "range"]:
        return bench_range_main(argv[2:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None or (args.command == "bench" and args.bench is None):
        # bare `fsd` (or `fsd bench`): what there is to run, with a line on each, as a usage error
        helper = parser if args.command is None else _subparser(parser, "bench")
        helper.print_help(sys.stderr)
        return EXIT_USAGE
    _check_args(args)
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    if args.command == "train":
        from fsd.tasks import run_train

        path = run_train(args)
        print(f"checkpoint: {path}")
        return 0
    if args.command == "eval":
        from fsd.tasks import run_eval

        try:
            result, table = run_eval(
                args.checkpoint,
                args.data,
                args.frames,
                args.device,
                args.batch_size,
                args.variant,
                args.precision,
                args.score_thresh,
                not args.no_stability,
            )
        except ValueError as exc:  # fsd.data.readers.load_split names the spec it cannot read
            if f"{args.data!r}" in str(exc):
                raise UserError(f"--data {args.data}: {exc}") from exc
            raise
        print(table)
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2))
        return 0
    if args.command == "sample":
        from fsd.tasks import write_sample

        print(write_sample(args.out, args.seed, args.sensor))
        return 0
    if args.command == "detect":
        from fsd.tasks import detect_files

        failed = detect_files(args, lambda text: print(text, flush=True))
        return 1 if failed else 0
    if args.command == "bench" and args.bench == "latency":
        from fsd.bench.latency import run_latency  # torch: only `fsd bench latency` pays for it

        result = run_latency(args)
        text = json.dumps(result, indent=2)
        if args.json:
            Path(args.json).write_text(text)
        print(text)
        return 0
    return EXIT_USAGE


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[name]


def _check_args(args: argparse.Namespace) -> None:
    """Refuse option values that would only fail later (after a model load, or a long run) as UserError."""
    from fsd.config import PRESETS

    if getattr(args, "device", None) is not None:
        check_device(args.device)
    if getattr(args, "preset", None) is not None and args.preset not in PRESETS:
        raise UserError(f"--preset {args.preset!r}: no such preset; presets are {', '.join(PRESETS)}")
    if args.command == "detect" and args.extent is not None and args.extent <= 0:
        raise UserError(f"--extent must be > 0 metres, got {args.extent}")
    if args.command == "eval":
        kind, _, split = args.data.partition(":")
        if kind == "sim" and split not in ("", "train", "val", "test"):
            raise UserError(f"--data {args.data}: a simulated split is sim:test, sim:val or sim:train")
        if args.frames is not None and args.frames < 0:
            raise UserError(f"--frames {args.frames}: must be >= 0 (0: all)")
    # an output file whose folder is missing would fail only after the whole run
    for name in ("json",) if args.command in ("eval", "bench") else ():
        out = getattr(args, name, None)
        if out and not Path(out).resolve().parent.is_dir():
            raise UserError(f"--{name} {out}: folder {Path(out).resolve().parent} does not exist")


if __name__ == "__main__":
    raise SystemExit(main())
