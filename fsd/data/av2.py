"""Argoverse 2 sensor-dataset reader: one lidar sweep with its cuboids, in the canonical frame.

Layout of a log: ``<log_dir>/sensors/lidar/<timestamp_ns>.feather`` (columns x, y, z float16 in the
egovehicle frame: origin at the rear-axle centre, x forward, y left, z up; intensity uint8; laser_number,
offset_ns) and ``<log_dir>/annotations.feather`` (one row per cuboid per timestamp: category,
length_m, width_m, height_m, qw..qz, tx_m..tz_m at the box centre, num_interior_pts). The quaternion is a
yaw about z, so ``yaw = 2 atan2(qz, qw)`` (x/y components, zero in the data, are ignored).
The canonical frame is the egovehicle frame lifted by ``AV2_GROUND_Z_OFFSET``.

Classes (AV2 26-class taxonomy -> CLASS_NAMES): REGULAR_VEHICLE -> car; LARGE_VEHICLE, BOX_TRUCK, TRUCK,
TRUCK_CAB -> truck; BUS, ARTICULATED_BUS, SCHOOL_BUS -> bus; PEDESTRIAN -> pedestrian; BICYCLIST,
MOTORCYCLIST -> cyclist. Everything else -> -1, including VEHICULAR_TRAILER (its own box behind a
TRUCK_CAB, like nuScenes' separate trailer class) and BICYCLE / MOTORCYCLE (AV2 labels the rider as a
separate BICYCLIST / MOTORCYCLIST box, so the vehicle box alone is not a "cyclist").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsd.data.raw import (
    GroundOffset,
    make_frame,
    normalise_intensity,
    resolve_mount,
)
from fsd.structures import CLASS_NAMES, Frame

#: Height of the egovehicle origin (rear axle) above the ground in metres. The fixture log measures
#: 0.38 / 0.42 m (densest low z-band 5-15 m out) for its two sweeps.
AV2_GROUND_Z_OFFSET = 0.40

#: AV2 category -> detector class name; categories not listed map to -1.
AV2_CLASS_MAP: dict[str, str] = {
    "REGULAR_VEHICLE": "car",
    "LARGE_VEHICLE": "truck",
    "BOX_TRUCK": "truck",
    "TRUCK": "truck",
    "TRUCK_CAB": "truck",
    "BUS": "bus",
    "ARTICULATED_BUS": "bus",
    "SCHOOL_BUS": "bus",
    "PEDESTRIAN": "pedestrian",
    "BICYCLIST": "cyclist",
    "MOTORCYCLIST": "cyclist",
}

_ANNOTATION_COLUMNS = (
    "timestamp_ns", "category", "length_m", "width_m", "height_m",
    "qw", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts",
)  # fmt: skip


def av2_label(category: str) -> int:
    """Detector label (index into CLASS_NAMES) of an AV2 category, -1 when we do not detect it."""
    cls = AV2_CLASS_MAP.get(category)
    return CLASS_NAMES.index(cls) if cls is not None else -1


def _feather():
    try:
        import pyarrow.feather as feather
    except ImportError as exc:  # pragma: no cover - pyarrow is a declared dependency of the data extra
        raise ImportError(
            "reading Argoverse 2 .feather files needs pyarrow (pip install 'fsd-service[data]')"
        ) from exc
    return feather


def av2_sweep_timestamps(log_dir: Path) -> list[int]:
    """Sorted timestamps (ns) of the sweeps present in ``log_dir/sensors/lidar``."""
    lidar_dir = Path(log_dir) / "sensors" / "lidar"
    if not lidar_dir.is_dir():
        raise FileNotFoundError(f"{log_dir} is not an AV2 log: no sensors/lidar/ folder")
    out = []
    for p in lidar_dir.glob("*.feather"):
        if p.stem.isdigit():
            out.append(int(p.stem))
    return sorted(out)


def read_av2_sweep(
    log_dir: Path, timestamp_ns: int | None = None, ground_z_offset: GroundOffset | None = None
) -> Frame:
    """One AV2 sweep (the first one of the log when ``timestamp_ns`` is None) with its cuboids.

    Returns a canonical Frame with points [N, 4] (x, y, z, intensity / 255) and the annotation rows of
    that timestamp (none when the log has no annotations.feather); ``num_points`` = num_interior_pts.
    """
    feather = _feather()
    log_dir = Path(log_dir)
    if timestamp_ns is None:
        stamps = av2_sweep_timestamps(log_dir)
        if not stamps:
            raise FileNotFoundError(f"{log_dir}/sensors/lidar holds no <timestamp_ns>.feather sweeps")
        timestamp_ns = stamps[0]
    sweep = log_dir / "sensors" / "lidar" / f"{int(timestamp_ns)}.feather"
    if not sweep.is_file():
        raise FileNotFoundError(f"no AV2 sweep {sweep}")
    table = feather.read_table(sweep)
    missing = [c for c in ("x", "y", "z", "intensity") if c not in table.column_names]
    if missing:
        raise ValueError(f"{sweep}: AV2 sweep lacks columns {missing} (has {table.column_names})")
    xyz = np.stack([table.column(c).to_numpy().astype(np.float32) for c in "xyz"], axis=1)  # [N, 3]
    inten = normalise_intensity(table.column("intensity").to_numpy(), 255.0)
    pts = np.concatenate([xyz, inten[:, None]], axis=1)  # [N, 4]

    boxes = np.zeros((0, 7))
    labels = np.zeros(0, np.int64)
    counts = None
    ann_path = log_dir / "annotations.feather"
    if ann_path.is_file():
        ann = feather.read_table(ann_path)
        missing = [c for c in _ANNOTATION_COLUMNS if c not in ann.column_names]
        if missing:
            raise ValueError(f"{ann_path}: annotations lack columns {missing}")
        rows = ann.column("timestamp_ns").to_numpy() == int(timestamp_ns)
        col = {c: ann.column(c).to_numpy(zero_copy_only=False)[rows] for c in _ANNOTATION_COLUMNS}
        yaw = 2.0 * np.arctan2(col["qz"].astype(np.float64), col["qw"].astype(np.float64))
        boxes = np.stack(
            [col["tx_m"], col["ty_m"], col["tz_m"], col["length_m"], col["width_m"], col["height_m"], yaw],
            axis=1,
        ).astype(np.float64)  # [M, 7]
        labels = np.array([av2_label(str(c)) for c in col["category"]], dtype=np.int64)
        counts = col["num_interior_pts"].astype(np.int64)
    mount = resolve_mount(ground_z_offset, AV2_GROUND_Z_OFFSET, pts)
    name = f"av2/{log_dir.name}/{int(timestamp_ns)}"
    return make_frame(pts, boxes, labels, mount, name, counts)
