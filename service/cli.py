"""`fsd-service` command line: run / publish / echo / health / demo. Parses flags and calls one function."""

from __future__ import annotations

import argparse
import json
import socket
import sys
from pathlib import Path

from fsd.errors import EXIT_USAGE, Parser, run_reporting
from service.settings import StartupError


def _zenoh_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh (flags override FSD_* environment variables)")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="session mode (default peer)")
    g.add_argument(
        "--listen", action="append", help="endpoint to listen on, repeatable (e.g. tcp/127.0.0.1:7447)"
    )
    g.add_argument("--connect", action="append", help="endpoint to connect to, repeatable")
    g.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config file used as the base")
    g.add_argument(
        "--multicast-scouting",
        action="store_true",
        default=None,
        help="enable UDP multicast scouting (off by default)",
    )


def _zenoh_overrides(args: argparse.Namespace) -> dict:
    return {
        "mode": args.mode,
        "listen": args.listen,
        "connect": args.connect,
        "zenoh_config": args.zenoh_config,
        "multicast_scouting": args.multicast_scouting,
    }


def build_parser() -> argparse.ArgumentParser:
    import fsd

    parser = Parser(
        prog="fsd-service",
        description="FSD LiDAR detection service on zenoh: a worker that detects objects in the point clouds "
        "published on the bus, and tools to publish, watch and check it. `fsd-service COMMAND --help` "
        "lists a command's options.",
        epilog="A user mistake (a missing file, a bad option value, no router) prints one line and exits "
        "with status 2.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {fsd.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")

    run = sub.add_parser("run", help="run the detection worker")
    _zenoh_flags(run)
    run.add_argument("--worker-id", help="worker id (default <host>-<pid>)")
    run.add_argument("--input-key", help="key expression of the clouds (default lidar/*/points)")
    run.add_argument(
        "--checkpoint",
        help="checkpoint file (.pt) or preset name whose shipped weights to use (default: the shipped 'cpu')",
    )
    run.add_argument("--device", help="torch device to run the model on: cpu, cuda or cuda:N (default: cpu)")
    run.add_argument("--max-batch", type=int, help="largest batch (default 4)")
    run.add_argument("--max-wait-ms", type=float, help="longest wait to fill a batch, ms (default 5)")
    run.add_argument("--inbox-depth", type=int, help="clouds kept per sensor (default 1: latest wins)")
    run.add_argument("--max-points", type=int, help="most points per cloud (default 2000000)")
    run.add_argument(
        "--max-bytes", type=int, help="largest accepted cloud payload, bytes (default 134217728 = 128 MiB)"
    )
    run.add_argument("--nonfinite", choices=["reject", "drop"], help="NaN/Inf policy (default reject)")
    run.add_argument("--health-period-s", type=float, help="health publication period, s (default 1)")
    run.add_argument("--warn-processing-ms", type=float, help="diagnostic warn threshold, ms (default 200)")
    run.add_argument(
        "--error-after-ms", type=float, help="sustained-over time before error, ms (default 1000)"
    )
    run.add_argument("--drain-timeout-s", type=float, help="SIGTERM drain timeout, s (default 10)")
    run.add_argument("--warmup-points", type=int, help="points of the warm-up cloud (default 20000, 0: skip)")
    run.add_argument(
        "--sensors", help='per-sensor settings as JSON, e.g. \'[{"sensor_id":"kitti","z_offset":1.73}]\''
    )
    run.add_argument(
        "--no-calibrate",
        dest="calibrate",
        action="store_const",
        const=False,
        help="do not estimate the mount of sensors without a --sensors entry (their clouds are taken as canonical)",
    )
    run.add_argument(
        "--calibrate-period-s",
        type=float,
        help="refine an ok mount estimate from one cloud per this many seconds (default 1)",
    )
    run.add_argument(
        "--heap-trim-period-s",
        type=float,
        help="return freed heap memory to the OS at most once per this many seconds (default 1; 0: off)",
    )
    run.add_argument(
        "--sharding",
        choices=["dynamic", "static"],
        help="dynamic (default): share sensors with the live workers; static: every sensor of --input-key",
    )
    run.add_argument(
        "--static-sensors",
        help="static sharding: serve exactly these sensor ids, comma list (e.g. front,rear)",
    )
    run.add_argument(
        "--score-thresh",
        metavar="SPEC",
        help="per-class minimum score of the published boxes: 0.3, one per class in class order "
        "(0.4,0.3,0.3,0.3,0.3) or class:value pairs (0.2,car:0.4) (default: the checkpoint's reporting "
        "threshold, InferenceConfig.report_thresh)",
    )
    run.add_argument("--membership-key", help="liveliness prefix of the dynamic pool (default fsd/workers)")
    ros = run.add_argument_group("ROS 2 over rmw_zenoh (README, ROS 2)")
    ros.add_argument(
        "--ros2-topic",
        dest="ros2_topics",
        metavar="TOPIC",
        action="append",
        help="sensor_msgs/msg/PointCloud2 topic to detect on, repeatable (e.g. /lidar/top; sensor id lidar.top)",
    )
    ros.add_argument(
        "--ros2-domain", type=int, metavar="ID", help="ROS domain id (default: ROS_DOMAIN_ID, else 0)"
    )
    ros.add_argument(
        "--ros2-output-topic",
        help="topic of the vision_msgs/msg/Detection3DArray output (default /fsd/detections)",
    )
    ros.add_argument(
        "--ros2-autoware-topic",
        metavar="TOPIC",
        help="also publish autoware_perception_msgs/msg/DetectedObjects on TOPIC "
        "(e.g. /perception/object_recognition/detection/objects; default: not published)",
    )
    ros.add_argument(
        "--ros2-distro",
        choices=["humble", "jazzy", "kilted", "rolling"],
        help="ROS 2 distro of the rmw_zenoh side (default: ROS_DISTRO, else jazzy); docs/ROS2.md, Distros",
    )
    ros.add_argument(
        "--ros2-rmw-zenoh",
        metavar="VERSION",
        help="rmw_zenoh_cpp version there, e.g. 0.2.3: only needed before Humble 0.1.2, Jazzy 0.2.4 and "
        "Rolling 0.6.0 (their attachment layout differs); default: a current release",
    )
    run.add_argument(
        "--debug-extra-latency-ms", type=float, help="testing: emulate a slower model, ms per batch"
    )

    pub = sub.add_parser(
        "publish", help="publish point clouds (simulated or from files), BLOCK congestion control"
    )
    _zenoh_flags(pub)
    pub.add_argument("--source", choices=["sim", "files"], default="sim")
    pub.add_argument("--sensor", action="append", help="sensor id, repeatable (default: front)")
    pub.add_argument(
        "--files", nargs="+", type=Path, default=[], help="KITTI .bin / AV2 .feather / nuScenes / .pcd / .npy"
    )
    pub.add_argument("--format", dest="fmt", help="file format (default: inferred)")
    pub.add_argument(
        "--frame",
        choices=["canonical", "sensor"],
        default="canonical",
        help="publish canonical or sensor-frame points",
    )
    pub.add_argument(
        "--rate", type=float, default=10.0, help="sweeps per second per sensor (0: as fast as possible)"
    )
    pub.add_argument("--count", type=int, default=0, help="sweeps per sensor (0: until interrupted)")
    pub.add_argument("--seed", type=int, default=0, help="simulator seed")
    pub.add_argument("--max-points", type=int, help="subsample each cloud to at most this many points")
    pub.add_argument("--wait-subscriber-s", type=float, default=10.0, help="wait for a subscriber first, s")

    echo = sub.add_parser("echo", help="print a live table of detections, health, latency and errors")
    _zenoh_flags(echo)
    echo.add_argument("--count", type=int, default=0, help="stop after this many detections (0: never)")
    echo.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    echo.add_argument("--no-health", action="store_true", help="hide health lines")

    view = sub.add_parser(
        "view", help="live Foxglove view of clouds, boxes, health and latency (WebSocket; --record to MCAP)"
    )
    _zenoh_flags(view)
    for action in view._actions:
        if action.dest == "mode":  # the view's own default (service/view.py, view_session_settings)
            action.help = "session mode (default client: the endpoint routes every publisher's data to it)"
    view.add_argument("--port", type=int, default=8765, help="Foxglove WebSocket port (default 8765; 0: any)")
    view.add_argument(
        "--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0 for all)"
    )
    view.add_argument(
        "--record", type=Path, metavar="FILE.mcap", help="also write every channel to this MCAP file"
    )
    view.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: never)")
    view.add_argument(
        "--ros2-domain",
        type=int,
        metavar="ID",
        help="ROS domain whose sensor_msgs/msg/PointCloud2 topics are shown (default: ROS_DOMAIN_ID, else 0)",
    )

    health = sub.add_parser("health", help="query worker health; exit 0 only when a worker is ready")
    _zenoh_flags(health)
    which = health.add_mutually_exclusive_group()
    which.add_argument("--worker-id", help="one worker (default: any)")
    which.add_argument(
        "--this-host",
        action="store_true",
        help="only workers with the default id of this host (<hostname>-<pid>): in a container, its own "
        "replica (a container HEALTHCHECK that a hung replica fails)",
    )
    health.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for an answer")
    health.add_argument("--json", action="store_true", help="print the full HealthV1 JSON")

    demo = sub.add_parser("demo", help="worker + simulated publisher + echo in one command, then a summary")
    demo.add_argument(
        "--frames",
        type=int,
        default=None,
        help="sweeps per sensor to publish (default: about 20 s at the rate)",
    )
    demo.add_argument("--sensors", type=int, default=1, help="number of simulated sensors")
    demo.add_argument(
        "--rate",
        type=float,
        default=None,
        help="sweeps per second per sensor (default: sized to this machine from a timed sweep, at most 10)",
    )
    demo.add_argument(
        "--checkpoint",
        default="cpu",
        help="checkpoint file (.pt) or preset name whose shipped weights to use (default: the shipped 'cpu')",
    )
    demo.add_argument(
        "--device", default="cpu", help="torch device to run the model on: cpu, cuda or cuda:N (default: cpu)"
    )
    demo.add_argument(
        "--max-points", type=int, help="subsample each simulated cloud to at most this many points"
    )
    demo.add_argument("--port", type=int, help="loopback port for the worker (default: a free one)")
    demo.add_argument("--quiet", action="store_true", help="print only the summary")
    demo.add_argument(
        "--view", type=int, default=None, metavar="PORT", help="also serve the Foxglove live view"
    )
    return parser


def _run(args: argparse.Namespace) -> int:
    from service.settings import load_worker_settings
    from service.worker import run_worker

    sensors = None
    if args.sensors is not None:
        try:
            sensors = json.loads(args.sensors)
        except json.JSONDecodeError as exc:
            raise StartupError(f"--sensors is not valid JSON: {exc}") from None
    settings = load_worker_settings(
        **_zenoh_overrides(args),
        worker_id=args.worker_id,
        input_key=args.input_key,
        checkpoint=args.checkpoint,
        device=args.device,
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        inbox_depth=args.inbox_depth,
        max_points=args.max_points,
        max_bytes=args.max_bytes,
        nonfinite=args.nonfinite,
        health_period_s=args.health_period_s,
        warn_processing_ms=args.warn_processing_ms,
        error_after_ms=args.error_after_ms,
        drain_timeout_s=args.drain_timeout_s,
        warmup_points=args.warmup_points,
        sensors=sensors,
        calibrate=args.calibrate,
        calibrate_period_s=args.calibrate_period_s,
        heap_trim_period_s=args.heap_trim_period_s,
        sharding=args.sharding,
        static_sensors=args.static_sensors,
        membership_key=args.membership_key,
        score_thresh=args.score_thresh,
        ros2_topics=args.ros2_topics,
        ros2_domain=args.ros2_domain,
        ros2_output_topic=args.ros2_output_topic,
        ros2_autoware_topic=args.ros2_autoware_topic,
        ros2_distro=args.ros2_distro,
        ros2_rmw_zenoh=args.ros2_rmw_zenoh,
        debug_extra_latency_ms=args.debug_extra_latency_ms,
    )
    return run_worker(settings)


def main(argv: list[str] | None = None) -> int:
    """Run one command. A user mistake (a StartupError, a missing file, a bad option value: fsd.errors) prints
    one line, ``fsd-service COMMAND: message``, and gives status 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # bare `fsd-service`: what there is to run, with a line on each
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    return run_reporting(f"fsd-service {args.command}", lambda: _command(args), extra=(StartupError,))


def _command(args: argparse.Namespace) -> int:
    if args.command == "run":
        return _run(args)
    if args.command == "demo":
        from service.demo import run_demo
        from service.settings import load_worker_settings

        # the demo's worker is a subprocess: refuse a bad checkpoint or device here, in one line
        load_worker_settings(checkpoint=args.checkpoint, device=args.device)

        return run_demo(
            frames=args.frames,
            num_sensors=args.sensors,
            rate_hz=args.rate,
            checkpoint=args.checkpoint,
            device=args.device,
            max_points=args.max_points,
            port=args.port,
            quiet=args.quiet,
            view_port=args.view,
        )
    from service.settings import load_client_settings

    settings = load_client_settings(**_zenoh_overrides(args))
    if args.command == "publish":
        from service.tools import run_publish

        return run_publish(
            settings,
            sensors=args.sensor or ["front"],
            source=args.source,
            files=args.files,
            fmt=args.fmt,
            frame=args.frame,
            rate_hz=args.rate,
            count=args.count,
            seed=args.seed,
            max_points=args.max_points,
            wait_subscriber_s=args.wait_subscriber_s,
        )
    if args.command == "view":
        from service.view import run_view

        return run_view(
            settings, args.port, args.host, args.record, args.duration, ros2_domain=args.ros2_domain
        )
    if args.command == "echo":
        from service.tools import run_echo

        return run_echo(settings, args.count, args.duration, not args.no_health)
    from service.tools import run_health

    worker_id = f"{socket.gethostname()}-$*" if args.this_host else args.worker_id
    return run_health(settings, worker_id, args.timeout, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
