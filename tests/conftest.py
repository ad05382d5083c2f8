"""Suite-wide set-up: where the real labelled fixtures are.

The tests read real data from the folder that FSD_REAL_DATA names (docs/ARCHITECTURE.md, "Real data"), as the
tools do; when it is unset, from the fixtures beside the clone (../shared/data/real). A test that needs a set the
folder lacks skips. Tests that must run without real data remove the variable from their subprocesses' env.
"""

from __future__ import annotations

import os
from pathlib import Path

from fsd.data.real_data import REAL_DATA_ENV

#: The fixtures beside the clone, the suite's default real-data folder.
FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"

if not os.environ.get(REAL_DATA_ENV, "").strip():
    os.environ[REAL_DATA_ENV] = str(FIXTURES)
