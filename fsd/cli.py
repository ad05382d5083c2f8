"""`fsd` command line: train / eval / detect / bench. Thin: parse, then call one library function."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fsd", description="Fully Sparse 3D Object Detection (FSD)")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("train", help="train a detector")
    sub.add_parser("eval", help="evaluate a checkpoint")
    sub.add_parser("detect", help="detect objects in one point-cloud file")
    sub.add_parser("bench", help="latency and range benchmarks")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    print(f"fsd {args.command}: not implemented yet", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
