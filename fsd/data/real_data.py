"""Where real labelled data lives: one folder, named by the environment variable ``FSD_REAL_DATA``.

The folder holds one sub-folder per set, each in its dataset's own format (docs/ARCHITECTURE.md, "Real data"):
``argoverse1/`` (Argoverse 1 logs), ``av2/sensor/val/`` (Argoverse 2 logs), ``kitti/training/`` (the KITTI
object layout) and ``nuscenes/`` (sweeps with their mmdet3d info pickle). A tool that needs real data takes an
explicit path and falls back to this folder; nothing in the product assumes where the folder is.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The environment variable that names the real-data folder.
REAL_DATA_ENV = "FSD_REAL_DATA"

#: The files some tools take from the folder when they are given none (globs relative to it).
AV2_SWEEPS = "av2/sensor/val/*/sensors/lidar/*.feather"
KITTI_SCANS = "kitti/training/velodyne/*.bin"


def real_data_root() -> Path | None:
    """The real-data folder named by $FSD_REAL_DATA, or None when the variable is unset or empty."""
    value = os.environ.get(REAL_DATA_ENV, "").strip()
    return Path(value).expanduser() if value else None


def resolve_real_data(given: str | Path | None, option: str) -> Path:
    """A tool's real-data folder: ``given`` (its ``option``) when set, else $FSD_REAL_DATA.

    Neither: SystemExit with one line that names both (the command lines print it as a user mistake)."""
    if given:
        return Path(given).expanduser()
    root = real_data_root()
    if root is None:
        raise SystemExit(
            f"no real data: pass {option} or set {REAL_DATA_ENV} to the real-data folder "
            '(docs/ARCHITECTURE.md, "Real data")'
        )
    return root


def default_av1_val(option: str = "--data") -> str:
    """The real validation split tools choose on when given none: ``av1-val:$FSD_REAL_DATA/argoverse1``
    (SystemExit naming ``option`` when the variable is unset)."""
    return f"av1-val:{resolve_real_data(None, option) / 'argoverse1'}"


def real_data_files(pattern: str) -> list[Path]:
    """The files matching ``pattern`` (e.g. KITTI_SCANS) under $FSD_REAL_DATA, sorted; none when it is unset."""
    root = real_data_root()
    return sorted(root.glob(pattern)) if root is not None else []


def first_av2_sweep() -> Path | None:
    """The first sweep (by log name, then time) under $FSD_REAL_DATA/av2/sensor/val, or None: the real cloud
    `fsd bench latency` and `fsd bench range` time when they are given no --input."""
    sweeps = real_data_files(AV2_SWEEPS)
    return sweeps[0] if sweeps else None


def read_first_av2_sweep():
    """first_av2_sweep() read with its labels (fsd.data.av2.read_av2_sweep: canonical frame), or None."""
    sweep = first_av2_sweep()
    if sweep is None:
        return None
    from fsd.data.av2 import read_av2_sweep

    return read_av2_sweep(sweep.resolve().parents[2], int(sweep.stem))
