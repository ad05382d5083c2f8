"""`fsd-service` command line: run / publish / echo / health / demo."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fsd-service", description="FSD detection service on zenoh")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in [
        ("run", "run the detection worker"),
        ("publish", "publish point clouds"),
        ("echo", "print detections, health and latency"),
        ("health", "query worker health"),
        ("demo", "worker + simulated publisher + echo in one command"),
    ]:
        sub.add_parser(name, help=text)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    print(f"fsd-service {args.command}: not implemented yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
