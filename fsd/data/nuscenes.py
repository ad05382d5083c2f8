"""nuScenes LIDAR_TOP reader: one ``.pcd.bin`` sweep with boxes from an mmdet3d v1.x info pickle.

``*.pcd.bin`` is float32 [N, 5] = x, y, z, intensity (0-255), ring in the LIDAR_TOP frame, which has
**x to the right, y forward**, z up; the sensor is about 1.8 m above the road. The canonical frame turns
it by -90 deg about z (so canonical x = LIDAR_TOP y = forward, canonical y = -LIDAR_TOP x = left; this is
the rotation part of the info's ``lidar2ego`` to within 1.4 deg) and lifts it by ``NUSCENES_GROUND_Z_OFFSET``.
The ring column is dropped so every reader yields x, y, z, intensity.

The info's ``instances[i].bbox_3d`` is ``(x, y, z, l, w, h, yaw)`` in the LIDAR_TOP frame with z at the
gravity centre and yaw about z from LIDAR_TOP's +x (checked: points-in-box counts match ``num_lidar_pts``
for 61 / 69 boxes, 14 / 69 under a bottom-centre reading). ``bbox_label_3d`` indexes
``metainfo.categories``. Classes: car -> car; truck, construction_vehicle -> truck; bus -> bus;
pedestrian -> pedestrian; bicycle, motorcycle (nuScenes boxes include the rider) -> cyclist;
trailer, traffic_cone, barrier and unlabelled (-1) -> -1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsd.data.raw import (
    GroundOffset,
    load_info_pickle,
    make_frame,
    normalise_intensity,
    resolve_mount,
    z_offset_transform,
)
from fsd.structures import CLASS_NAMES, Frame

#: LIDAR_TOP height above the road (metres). The fixture's lidar2ego puts the sensor 1.84 m above the
#: ego origin; its densest low z-band 5-15 m out is 1.68 m below the sensor (the scene slopes: 1st
#: percentile 2.27 m below).
NUSCENES_GROUND_Z_OFFSET = 1.80

#: Rotation about z (radians) from LIDAR_TOP (x right, y forward) to the canonical x-forward frame.
NUSCENES_LIDAR_YAW = -np.pi / 2

#: nuScenes detection category -> detector class name; others map to -1.
NUSCENES_CLASS_MAP: dict[str, str] = {
    "car": "car",
    "truck": "truck",
    "construction_vehicle": "truck",
    "bus": "bus",
    "pedestrian": "pedestrian",
    "bicycle": "cyclist",
    "motorcycle": "cyclist",
}

#: mmdet3d's default nuScenes category order (used when an info pickle has no metainfo.categories).
NUSCENES_CATEGORIES = (
    "car", "truck", "trailer", "bus", "construction_vehicle",
    "bicycle", "motorcycle", "pedestrian", "traffic_cone", "barrier",
)  # fmt: skip


def nuscenes_label(category: str) -> int:
    """Detector label (index into CLASS_NAMES) of a nuScenes category, -1 when we do not detect it."""
    cls = NUSCENES_CLASS_MAP.get(category)
    return CLASS_NAMES.index(cls) if cls is not None else -1


def nuscenes_canonical_from_sensor(ground_z_offset: float = NUSCENES_GROUND_Z_OFFSET) -> np.ndarray:
    """Canonical-from-LIDAR_TOP transform [4, 4] float64 (exact -90 deg turn about z, then lift)."""
    return z_offset_transform(ground_z_offset, NUSCENES_LIDAR_YAW)


def read_nuscenes(
    pcd_bin: Path,
    info_pkl: Path | None = None,
    ground_z_offset: GroundOffset | None = None,
    num_columns: int = 5,
) -> Frame:
    """A nuScenes LIDAR_TOP sweep as a canonical Frame; boxes from an mmdet3d v1.x info when given.

    The info entry is the one whose ``lidar_points.lidar_path`` names ``pcd_bin`` (or the only entry).
    ``num_points`` is the stored ``num_lidar_pts``. Without ``info_pkl`` the frame has no boxes.
    """
    pcd_bin = Path(pcd_bin)
    if not pcd_bin.is_file():
        raise FileNotFoundError(f"no nuScenes sweep {pcd_bin}")
    flat = np.fromfile(pcd_bin, dtype="<f4")
    if len(flat) % num_columns:
        raise ValueError(f"{pcd_bin}: {len(flat)} float32 values is not a multiple of {num_columns} columns")
    raw = flat.reshape(-1, num_columns)
    pts = np.concatenate([raw[:, :3], normalise_intensity(raw[:, 3], 255.0)[:, None]], axis=1)  # [N, 4]

    boxes = np.zeros((0, 7))
    labels = np.zeros(0, np.int64)
    counts = None
    if info_pkl is not None:
        boxes, labels, counts = _read_info_boxes(Path(info_pkl), pcd_bin)
    # The estimate ("auto") runs on sensor-frame points and levels them; the turn about z comes after.
    if isinstance(ground_z_offset, str):
        tf = z_offset_transform(0.0, NUSCENES_LIDAR_YAW) @ resolve_mount(
            ground_z_offset, NUSCENES_GROUND_Z_OFFSET, pts
        )
    else:
        offset = NUSCENES_GROUND_Z_OFFSET if ground_z_offset is None else float(ground_z_offset)
        tf = nuscenes_canonical_from_sensor(offset)
    name = f"nuscenes/{pcd_bin.name.removesuffix('.pcd.bin')}"
    return make_frame(pts, boxes, labels, tf, name, counts)


def _read_info_boxes(info_pkl: Path, pcd_bin: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    info = load_info_pickle(info_pkl)
    if not isinstance(info, dict) or "data_list" not in info:
        raise ValueError(f"{info_pkl}: not an mmdet3d v1.x info pickle (no 'data_list')")
    entries = info["data_list"]
    entry = next(
        (
            e
            for e in entries
            if Path(str(e.get("lidar_points", {}).get("lidar_path", ""))).name == pcd_bin.name
        ),
        entries[0] if len(entries) == 1 else None,
    )
    if entry is None:
        raise ValueError(f"{info_pkl}: no entry whose lidar_points.lidar_path is {pcd_bin.name}")
    cats = info.get("metainfo", {}).get("categories")
    index_to_name = {v: k for k, v in cats.items()} if cats else dict(enumerate(NUSCENES_CATEGORIES))
    insts = entry.get("instances", [])
    boxes = np.array([i["bbox_3d"] for i in insts], dtype=np.float64).reshape(-1, 7)
    if len(insts) and boxes.shape != (len(insts), 7):
        raise ValueError(f"{info_pkl}: bbox_3d must have 7 values (x, y, z, l, w, h, yaw)")
    labels = np.array(
        [nuscenes_label(index_to_name.get(int(i["bbox_label_3d"]), "")) for i in insts], np.int64
    )
    counts = np.array([int(i.get("num_lidar_pts", -1)) for i in insts], dtype=np.int64)
    return boxes, labels, counts


def nuscenes_info_sweeps(info_pkl: Path) -> list[Path]:
    """The LIDAR_TOP files an info pickle lists, resolved next to the pickle or in samples/LIDAR_TOP/."""
    info_pkl = Path(info_pkl)
    info = load_info_pickle(info_pkl)
    if not isinstance(info, dict) or "data_list" not in info:
        raise ValueError(f"{info_pkl}: not an mmdet3d v1.x info pickle (no 'data_list')")
    out = []
    for entry in info["data_list"]:
        name = Path(str(entry.get("lidar_points", {}).get("lidar_path", ""))).name
        candidates = [info_pkl.parent / name, info_pkl.parent / "samples" / "LIDAR_TOP" / name]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise FileNotFoundError(
                f"{info_pkl}: sweep {name} not found in {[str(c.parent) for c in candidates]}"
            )
        out.append(found)
    return out
