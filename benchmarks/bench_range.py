"""Range scaling, FSD vs the dense BEV counterpart (paper Fig. 5 / Table 4): a thin wrapper of `fsd bench range`.

.venv/bin/python benchmarks/bench_range.py --json out.json --png docs/range_scaling.png
"""

from __future__ import annotations

import sys

from fsd.cli import bench_range_main as main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
