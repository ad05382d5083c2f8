"""KITTI 3D object reader: Velodyne scans and camera-frame labels converted to canonical LiDAR boxes.

Layout: ``root/velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance in the Velodyne frame: x forward,
y left, z up, sensor about 1.73 m above the road), ``root/label_2/NNNNNN.txt`` and ``root/calib/NNNNNN.txt``.
Labels are ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry`` in the rectified camera-2 frame with
``(x, y, z)`` at the bottom-face centre. Conversion (checked against OpenPCDet's ``gt_boxes_lidar``):
``c = inv(R0_rect @ Tr_velo_to_cam) @ [x, y, z, 1]``, ``c.z += h / 2``, dims ``(l, w, h)``,
``yaw = -ry - pi / 2``. The canonical frame is the Velodyne frame lifted by ``KITTI_GROUND_Z_OFFSET``.

Classes: Car, Van -> car; Truck -> truck; Pedestrian, Person_sitting -> pedestrian; Cyclist -> cyclist;
Tram, Misc and anything else -> -1; DontCare rows are dropped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsd.data.raw import GroundOffset, load_info_pickle, make_frame, resolve_mount
from fsd.structures import BOX_DIM, CLASS_NAMES, Frame, wrap_angle

#: Height of the HDL-64E above the road in KITTI's recording car (metres). The fixture's ground
#: (densest low z-band 5-15 m out) measures 1.63-1.74 m below the sensor.
KITTI_GROUND_Z_OFFSET = 1.73

#: KITTI label type -> detector class name (types not listed map to -1; DontCare is dropped).
KITTI_CLASS_MAP: dict[str, str] = {
    "Car": "car",
    "Van": "car",
    "Truck": "truck",
    "Pedestrian": "pedestrian",
    "Person_sitting": "pedestrian",
    "Cyclist": "cyclist",
}

#: mmdet3d's KITTI class order, which ``bbox_label_3d`` in its v1.x info pickles indexes (-1 = DontCare).
MMDET3D_KITTI_CLASSES = ("Pedestrian", "Cyclist", "Car", "Van", "Truck", "Person_sitting", "Tram", "Misc")


def kitti_label(type_name: str) -> int:
    """Detector label (index into CLASS_NAMES) of a KITTI object type, -1 when we do not detect it."""
    cls = KITTI_CLASS_MAP.get(type_name)
    return CLASS_NAMES.index(cls) if cls is not None else -1


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """KITTI calibration file -> {"P2": [3, 4], "R0_rect": [4, 4], "Tr_velo_to_cam": [4, 4]} float64.

    Accepts the object-benchmark key names and the raw/tracking ones (``R_rect``, ``Tr_velo_cam``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no KITTI calibration file {path}")
    raw: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        try:
            raw[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{path}: non-numeric calibration entry {key.strip()!r}") from exc
    r0 = raw.get("R0_rect", raw.get("R_rect"))
    velo = raw.get("Tr_velo_to_cam", raw.get("Tr_velo_cam"))
    if r0 is None or velo is None or r0.size != 9 or velo.size != 12:
        raise ValueError(
            f"{path}: needs R0_rect (9 values) and Tr_velo_to_cam (12 values); found {sorted(raw)}"
        )
    out = {"R0_rect": np.eye(4), "Tr_velo_to_cam": np.eye(4)}
    out["R0_rect"][:3, :3] = r0.reshape(3, 3)
    out["Tr_velo_to_cam"][:3, :4] = velo.reshape(3, 4)
    if "P2" in raw and raw["P2"].size == 12:
        out["P2"] = raw["P2"].reshape(3, 4)
    return out


def camera_boxes_to_lidar(boxes_cam: np.ndarray, lidar_to_rect_cam: np.ndarray) -> np.ndarray:
    """KITTI camera boxes [M, 7] (x, y, z bottom centre, l, h, w, ry) -> Velodyne boxes [M, 7] float64.

    lidar_to_rect_cam: [4, 4] = R0_rect @ Tr_velo_to_cam. Output is gravity-centre (x, y, z, l, w, h, yaw).
    """
    b = np.asarray(boxes_cam, dtype=np.float64).reshape(-1, 7)
    homo = np.concatenate([b[:, :3], np.ones((len(b), 1))], axis=1)  # [M, 4]
    centre = homo @ np.linalg.inv(lidar_to_rect_cam).T  # [M, 4]
    length, h, w, ry = b[:, 3], b[:, 4], b[:, 5], b[:, 6]
    out = np.stack(
        [centre[:, 0], centre[:, 1], centre[:, 2] + h / 2, length, w, h, wrap_angle(-ry - np.pi / 2)], 1
    )
    return out  # [M, 7]


def read_kitti_labels(path: Path) -> tuple[list[str], np.ndarray]:
    """KITTI label_2 file -> (types, camera boxes [M, 7] (x, y, z, l, h, w, ry)), DontCare rows dropped."""
    path = Path(path)
    types: list[str] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (15, 16):
            raise ValueError(
                f"{path}:{lineno}: a KITTI label has 15 fields (16 with score), got {len(parts)}"
            )
        if parts[0] == "DontCare":
            continue
        try:
            h, w, length, x, y, z, ry = (float(v) for v in parts[8:15])
        except ValueError as exc:
            raise ValueError(f"{path}:{lineno}: non-numeric box fields in {line!r}") from exc
        types.append(parts[0])
        rows.append([x, y, z, length, h, w, ry])
    return types, np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def read_kitti(
    root: Path,
    frame_id: str,
    info_pkl: Path | None = None,
    ground_z_offset: GroundOffset | None = None,
) -> Frame:
    """One KITTI frame from ``root`` (a folder holding velodyne/, label_2/, calib/) as a canonical Frame.

    Without label_2/<frame_id>.txt (the testing split) the frame has no boxes. ``info_pkl``, an OpenPCDet
    ``kitti_infos_*.pkl``, supplies ``num_points`` (its ``num_points_in_gt``) when given.
    """
    root = Path(root)
    velo = root / "velodyne" / f"{frame_id}.bin"
    if not velo.is_file():
        raise FileNotFoundError(f"no KITTI scan {velo} (expected root/velodyne/{frame_id}.bin)")
    flat = np.fromfile(velo, dtype="<f4")
    if len(flat) % 4:
        raise ValueError(f"{velo}: {len(flat)} float32 values is not a multiple of 4 (x, y, z, reflectance)")
    pts = flat.reshape(-1, 4).copy()  # [N, 4]
    pts[:, 3] = np.clip(pts[:, 3], 0.0, 1.0)
    label_path = root / "label_2" / f"{frame_id}.txt"
    if label_path.is_file():
        types, boxes_cam = read_kitti_labels(label_path)
        calib = read_kitti_calib(root / "calib" / f"{frame_id}.txt")
        boxes = camera_boxes_to_lidar(boxes_cam, calib["R0_rect"] @ calib["Tr_velo_to_cam"])
    else:
        types, boxes = [], np.zeros((0, BOX_DIM))
    labels = np.array([kitti_label(t) for t in types], dtype=np.int64)
    num_points = None
    if info_pkl is not None:
        num_points = _num_points_from_openpcdet_info(Path(info_pkl), frame_id, types)
    mount = resolve_mount(ground_z_offset, KITTI_GROUND_Z_OFFSET, pts)
    return make_frame(pts, boxes, labels, mount, f"kitti/{frame_id}", num_points)


def _num_points_from_openpcdet_info(info_pkl: Path, frame_id: str, types: list[str]) -> np.ndarray:
    infos = load_info_pickle(info_pkl)
    for info in infos:
        if str(info.get("point_cloud", {}).get("lidar_idx")) == frame_id:
            annos = info["annos"]
            names = [str(n) for n in annos["name"]]
            counts = np.asarray(annos["num_points_in_gt"], dtype=np.int64)
            kept = [i for i, n in enumerate(names) if n != "DontCare"]
            if [names[i] for i in kept] != types:
                raise ValueError(f"{info_pkl}: objects of {frame_id} {names} do not match label_2 {types}")
            return counts[kept]
    raise ValueError(f"{info_pkl}: no info for KITTI frame {frame_id}")


def read_kitti_mmdet3d(bin_path: Path, info_pkl: Path, ground_z_offset: GroundOffset | None = None) -> Frame:
    """A KITTI scan with an mmdet3d v1.x info pickle (``data_list[i].instances``) as a canonical Frame.

    The info entry is the one whose ``lidar_points.lidar_path`` has ``bin_path``'s file name (or the only
    one). Its ``bbox_3d`` is camera-frame bottom-centre ``(x, y, z, l, h, w, ry)``, converted with
    ``images.CAM2.lidar2cam`` (= R0_rect @ Tr_velo_to_cam); ``bbox_label_3d`` -1 (DontCare) is dropped.
    ``num_points`` is the stored ``num_lidar_pts``.
    """
    bin_path, info_pkl = Path(bin_path), Path(info_pkl)
    if not bin_path.is_file():
        raise FileNotFoundError(f"no KITTI scan {bin_path}")
    flat = np.fromfile(bin_path, dtype="<f4")
    if len(flat) % 4:
        raise ValueError(f"{bin_path}: {len(flat)} float32 values is not a multiple of 4")
    pts = flat.reshape(-1, 4).copy()
    pts[:, 3] = np.clip(pts[:, 3], 0.0, 1.0)
    info = load_info_pickle(info_pkl)
    if not isinstance(info, dict) or "data_list" not in info:
        raise ValueError(f"{info_pkl}: not an mmdet3d v1.x info pickle (no 'data_list')")
    entry = _mmdet3d_entry(info["data_list"], bin_path, info_pkl)
    try:
        lidar2cam = np.asarray(entry["images"]["CAM2"]["lidar2cam"], dtype=np.float64)
    except KeyError as exc:
        raise ValueError(f"{info_pkl}: entry for {bin_path.name} has no images.CAM2.lidar2cam") from exc
    insts = [i for i in entry.get("instances", []) if int(i["bbox_label_3d"]) >= 0]
    boxes_cam = np.array([i["bbox_3d"] for i in insts], dtype=np.float64).reshape(-1, 7)
    labels = np.array([kitti_label(MMDET3D_KITTI_CLASSES[int(i["bbox_label_3d"])]) for i in insts], np.int64)
    counts = np.array([int(i.get("num_lidar_pts", -1)) for i in insts], dtype=np.int64)
    boxes = camera_boxes_to_lidar(boxes_cam, lidar2cam)
    mount = resolve_mount(ground_z_offset, KITTI_GROUND_Z_OFFSET, pts)
    return make_frame(pts, boxes, labels, mount, f"kitti/{bin_path.stem}", counts)


def _mmdet3d_entry(data_list: list[dict], bin_path: Path, info_pkl: Path) -> dict:
    for entry in data_list:
        if Path(str(entry.get("lidar_points", {}).get("lidar_path", ""))).name == bin_path.name:
            return entry
    if len(data_list) == 1:
        return data_list[0]
    raise ValueError(f"{info_pkl}: no entry whose lidar_points.lidar_path is {bin_path.name}")


def kitti_frame_ids(root: Path) -> list[str]:
    """Sorted frame ids of ``root/velodyne/*.bin``."""
    velo = Path(root) / "velodyne"
    if not velo.is_dir():
        raise FileNotFoundError(f"{root} is not a KITTI split folder: no velodyne/ subfolder")
    return sorted(p.stem for p in velo.glob("*.bin"))
