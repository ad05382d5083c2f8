"""Benchmarks behind `fsd bench`: the library part (the argparse programs are in fsd.cli).

- ``fsd.bench.latency``: whole-model and per-stage latency of one detector on one cloud (`fsd bench latency`).
- ``fsd.bench.range``: FSD against its dense counterpart across perception ranges (`fsd bench range`).
"""
