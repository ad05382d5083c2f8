"""Argoverse 1 (3D tracking) reader: one lidar sweep with its amodal cuboids, in the canonical frame.

Layout of a log: ``<log_dir>/lidar/PC_<timestamp_ns>.ply`` (binary little-endian PLY: float x, y, z,
uchar intensity, ushort laser_number; both roof lidars merged, in the egovehicle frame: origin at the
rear-axle centre, x forward, y left, z up) and ``<log_dir>/per_sweep_annotations_amodal/
tracked_object_labels_<timestamp_ns>.json`` (a list of boxes: ``center {x,y,z}`` at the box centre,
``rotation {x,y,z,w}`` a yaw quaternion, ``length``, ``width``, ``height``, ``label_class``, in the same
frame). The canonical frame is the egovehicle frame lifted by ``AV1_GROUND_Z_OFFSET``.

Classes: VEHICLE -> car; LARGE_VEHICLE -> truck; BUS, SCHOOL_BUS -> bus; PEDESTRIAN -> pedestrian;
BICYCLIST, MOTORCYCLIST -> cyclist. Everything else -> -1 (ignored by the evaluation), including
TRAILER, ON_ROAD_OBSTACLE, OTHER_MOVER and the BICYCLE / MOTORCYCLE vehicle boxes (their riders are
labelled apart, as in AV2). Argoverse labels only objects near the drivable area, so a detection far
from every label may be a real, unlabelled object (see fsd.evaluate's false-positive rule).

The labels carry no point counts: ``num_points`` is counted here with the project's points-in-box test
(fsd.sim.simulate.points_in_boxes, as the augmentation counts them).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fsd.data.raw import GroundOffset, make_frame, normalise_intensity, resolve_mount
from fsd.sim.simulate import points_in_boxes
from fsd.structures import CLASS_NAMES, Frame

#: Height of the egovehicle origin (rear axle) above the ground in metres: the median over the 79 shipped
#: sweeps of the fixture log of the ground plane 5-15 m out (fsd.data.raw.estimate_ground_z) is 0.31, and the
#: median bottom of the 603 labelled cars within 20 m holding > 50 points is 0.33 below the origin.
AV1_GROUND_Z_OFFSET = 0.32

#: AV1 label_class -> detector class name; classes not listed map to -1.
AV1_CLASS_MAP: dict[str, str] = {
    "VEHICLE": "car",
    "LARGE_VEHICLE": "truck",
    "BUS": "bus",
    "SCHOOL_BUS": "bus",
    "PEDESTRIAN": "pedestrian",
    "BICYCLIST": "cyclist",
    "MOTORCYCLIST": "cyclist",
}

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}  # fmt: skip


def av1_label(label_class: str) -> int:
    """Detector label (index into CLASS_NAMES) of an AV1 label_class, -1 when we do not detect it."""
    cls = AV1_CLASS_MAP.get(label_class)
    return CLASS_NAMES.index(cls) if cls is not None else -1


def read_ply_points(path: Path) -> dict[str, np.ndarray]:
    """The vertex properties of a binary little-endian (or ASCII) PLY file as name -> [N] arrays."""
    path = Path(path)
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file (no 'ply' magic line)")
        fmt, count, props, in_vertex = None, None, [], False
        while True:
            line = fh.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                in_vertex = words[1] == "vertex"
                if in_vertex:
                    count = int(words[2])
            elif words[0] == "property" and in_vertex:
                if words[1] == "list":
                    raise ValueError(f"{path}: list properties on vertices are not supported")
                if words[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unknown PLY property type {words[1]!r}")
                props.append((words[2], _PLY_TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if count is None or not props:
            raise ValueError(f"{path}: PLY header declares no vertex element with properties")
        if fmt == "binary_little_endian":
            data = np.frombuffer(fh.read(), dtype=np.dtype(props), count=count)
        elif fmt == "ascii":
            table = np.loadtxt(fh, max_rows=count, ndmin=2)
            return {name: table[:, i] for i, (name, _) in enumerate(props)}
        else:
            raise ValueError(f"{path}: PLY format {fmt!r} is not supported (binary_little_endian or ascii)")
    return {name: np.asarray(data[name]) for name, _ in props}


def av1_sweep_timestamps(log_dir: Path) -> list[int]:
    """Sorted timestamps (ns) of the sweeps in ``log_dir/lidar`` (files ``PC_<timestamp_ns>.ply``)."""
    lidar_dir = Path(log_dir) / "lidar"
    if not lidar_dir.is_dir():
        raise FileNotFoundError(f"{log_dir} is not an Argoverse 1 log: no lidar/ folder")
    return sorted(int(p.stem[3:]) for p in lidar_dir.glob("PC_*.ply") if p.stem[3:].isdigit())


def read_av1_labels(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Boxes [M, 7] (egovehicle frame, gravity centre) and labels [M] of one per-sweep label JSON."""
    rows = json.loads(Path(path).read_text())
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of boxes")
    boxes = np.zeros((len(rows), 7))
    labels = np.zeros(len(rows), np.int64)
    for i, row in enumerate(rows):
        try:
            c, q = row["center"], row["rotation"]
            yaw = 2.0 * np.arctan2(float(q["z"]), float(q["w"]))
            boxes[i] = (c["x"], c["y"], c["z"], row["length"], row["width"], row["height"], yaw)
            labels[i] = av1_label(str(row["label_class"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: box {i} lacks a field ({exc})") from exc
    return boxes, labels


def read_av1_sweep(
    log_dir: Path, timestamp_ns: int | None = None, ground_z_offset: GroundOffset | None = None
) -> Frame:
    """One AV1 sweep (the first of the log when ``timestamp_ns`` is None) with its amodal cuboids.

    Returns a canonical Frame with points [N, 4] (x, y, z, intensity / 255) and the labels of that sweep
    (none when the log has no label file for it); ``num_points`` counts the sweep's points in each box.
    """
    log_dir = Path(log_dir)
    if timestamp_ns is None:
        stamps = av1_sweep_timestamps(log_dir)
        if not stamps:
            raise FileNotFoundError(f"{log_dir}/lidar holds no PC_<timestamp_ns>.ply sweeps")
        timestamp_ns = stamps[0]
    sweep = log_dir / "lidar" / f"PC_{int(timestamp_ns)}.ply"
    if not sweep.is_file():
        raise FileNotFoundError(f"no Argoverse 1 sweep {sweep}")
    cols = read_ply_points(sweep)
    missing = [c for c in ("x", "y", "z", "intensity") if c not in cols]
    if missing:
        raise ValueError(f"{sweep}: AV1 sweep lacks properties {missing} (has {sorted(cols)})")
    xyz = np.stack([cols[c].astype(np.float32) for c in "xyz"], axis=1)  # [N, 3]
    inten = normalise_intensity(cols["intensity"], 255.0)
    pts = np.concatenate([xyz, inten[:, None]], axis=1)  # [N, 4]
    label_file = log_dir / "per_sweep_annotations_amodal" / f"tracked_object_labels_{int(timestamp_ns)}.json"
    boxes, labels = np.zeros((0, 7)), np.zeros(0, np.int64)
    if label_file.is_file():
        boxes, labels = read_av1_labels(label_file)
    counts = points_in_boxes(xyz, boxes).sum(axis=0).astype(np.int64)
    mount = resolve_mount(ground_z_offset, AV1_GROUND_Z_OFFSET, pts)
    name = f"av1/{log_dir.name}/{int(timestamp_ns)}"
    return make_frame(pts, boxes, labels, mount, name, counts)


def av1_logs(root: Path) -> list[Path]:
    """Every AV1 log under root (root itself when it holds lidar/PC_*.ply), sorted."""
    root = Path(root)
    if (root / "lidar").is_dir():
        return [root]
    return sorted(p.parent for p in root.rglob("lidar") if p.is_dir() and any(p.glob("PC_*.ply")))
