"""One entry point for every LiDAR file format: ``read_frame`` (format inferred from the path) and
``load_split`` (evaluation specs such as ``kitti:DIR`` and ``av2:DIR``).

Each returns ``fsd.structures.Frame`` in the canonical frame (ground at z = 0, x forward); detections go
back to the file's frame with ``Detections.transformed(frame.sensor_from_canonical)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fsd.data.av1 import av1_logs, av1_sweep_timestamps, read_av1_sweep
from fsd.data.av2 import av2_sweep_timestamps, read_av2_sweep
from fsd.data.kitti import kitti_frame_ids, read_kitti, read_kitti_mmdet3d
from fsd.data.nuscenes import nuscenes_info_sweeps, read_nuscenes
from fsd.data.pcd import read_pcd_frame
from fsd.data.raw import read_bin, read_npy
from fsd.structures import Frame

FORMATS = ("kitti", "av2", "av1", "nuscenes", "pcd", "npy", "bin")

#: Evaluation split kinds accepted by ``load_split`` ("KIND:DIR").
SPLIT_KINDS = ("kitti", "av2", "nuscenes", "av1", "av1-train", "av1-val")

#: Share of each Argoverse 1 log's sweeps (in time order, rounded down) in the av1-train split; av1-val
#: holds the rest: 52 and 27 of the 79 sweeps of the shipped real log.
AV1_TRAIN_SHARE = 2 / 3


def av1_split_timestamps(log_dir: Path, part: str) -> list[int]:
    """The sweep timestamps of one AV1 log in split part "all", "train" (the first AV1_TRAIN_SHARE of the
    sweeps in time) or "val" (the rest): a split by time, never interleaved."""
    stamps = av1_sweep_timestamps(log_dir)
    cut = int(len(stamps) * AV1_TRAIN_SHARE)
    return {"all": stamps, "train": stamps[:cut], "val": stamps[cut:]}[part]


def _is_kitti_velodyne(path: Path) -> bool:
    return (
        path.suffix == ".bin"
        and path.parent.name == "velodyne"
        and ((path.parent.parent / "calib").is_dir() or (path.parent.parent / "label_2").is_dir())
    )


def _is_av2_sweep(path: Path) -> bool:
    return (
        path.suffix == ".feather"
        and path.stem.isdigit()
        and path.parent.name == "lidar"
        and path.parent.parent.name == "sensors"
    )


def _is_av1_sweep(path: Path) -> bool:
    return (
        path.suffix == ".ply"
        and path.stem.startswith("PC_")
        and path.stem[3:].isdigit()
        and path.parent.name == "lidar"
    )


def infer_format(path: str | Path) -> str:
    """The reader format of a point file, judged from its name and the folders around it.

    ``velodyne/NNNNNN.bin`` beside ``calib/`` or ``label_2/`` -> kitti; ``sensors/lidar/<ts>.feather`` ->
    av2; ``lidar/PC_<ts>.ply`` -> av1; ``*.pcd.bin`` -> nuscenes; ``.pcd`` -> pcd; ``.npy`` -> npy; other ``.bin`` -> bin.
    """
    path = Path(path)
    name = path.name.lower()
    if _is_kitti_velodyne(path):
        return "kitti"
    if _is_av2_sweep(path):
        return "av2"
    if _is_av1_sweep(path):
        return "av1"
    if name.endswith(".pcd.bin"):
        return "nuscenes"
    if name.endswith(".pcd"):
        return "pcd"
    if name.endswith(".npy"):
        return "npy"
    if name.endswith(".bin"):
        return "bin"
    raise ValueError(
        f"cannot tell the point format of {path}: expected .bin, .pcd.bin, .pcd, .npy, an AV2 "
        f"sensors/lidar/<timestamp_ns>.feather or an Argoverse 1 lidar/PC_<timestamp_ns>.ply; "
        f"pass format= one of {FORMATS}"
    )


def read_frame(path: str | Path, format: str | None = None, **options: Any) -> Frame:
    """Read one LiDAR frame of any supported format as a canonical Frame.

    ``format`` is one of FORMATS, or None to infer it (``infer_format``). ``options`` go to the reader:
    all take ``ground_z_offset`` (metres added to z, or "auto"; default: the dataset's constant, 0 for
    pcd/npy/bin); kitti takes ``info_pkl`` (OpenPCDet infos for num_points, or an mmdet3d v1.x info for a
    scan outside the KITTI layout); nuscenes takes ``info_pkl`` (boxes; points only without it); pcd takes
    ``intensity_field``, ``intensity_scale``; npy/bin take ``columns``, ``intensity_scale`` and bin also
    ``num_columns``, ``dtype``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such point file: {path}")
    fmt = infer_format(path) if format is None else format
    if fmt not in FORMATS:
        raise ValueError(f"unknown point format {fmt!r} for {path}; expected one of {FORMATS}")
    try:
        if fmt == "kitti":
            if _is_kitti_velodyne(path):
                return read_kitti(path.parent.parent, path.stem, **options)
            info = options.pop("info_pkl", None)
            if info is None:
                raise ValueError(
                    f"{path}: a KITTI scan outside a velodyne/ + calib/ layout needs info_pkl= (mmdet3d v1.x info)"
                )
            return read_kitti_mmdet3d(path, info, **options)
        if fmt == "av2":
            if not _is_av2_sweep(path):
                raise ValueError(f"{path}: an AV2 sweep must be <log>/sensors/lidar/<timestamp_ns>.feather")
            return read_av2_sweep(path.parents[2], int(path.stem), **options)
        if fmt == "av1":
            if not _is_av1_sweep(path):
                raise ValueError(f"{path}: an Argoverse 1 sweep must be <log>/lidar/PC_<timestamp_ns>.ply")
            return read_av1_sweep(path.parents[1], int(path.stem[3:]), **options)
        if fmt == "nuscenes":
            return read_nuscenes(path, options.pop("info_pkl", None), **options)
        if fmt == "pcd":
            return read_pcd_frame(path, **options)
        if fmt == "npy":
            return read_npy(path, **options)
        return read_bin(path, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ValueError(f"{path}: option not understood by the {fmt} reader ({exc})") from exc
        raise


def load_split(spec: str) -> list[Frame]:
    """All labelled frames of an evaluation split spec ``KIND:DIR``.

    ``kitti:DIR``: every scan of DIR/training (or DIR itself when it holds velodyne/). ``av2:DIR``: every
    sweep of every log under DIR (DIR may be a log, a split folder or a dataset root) that has an
    annotations.feather. ``nuscenes:INFO_PKL``: every sweep listed by an mmdet3d v1.x info pickle.
    ``av1:DIR``: every sweep of every Argoverse 1 log under DIR; ``av1-train:DIR`` / ``av1-val:DIR``: the
    first two thirds of each log's sweeps in time / the rest (av1_split_timestamps).
    """
    kind, sep, where = spec.partition(":")
    if not sep or kind not in SPLIT_KINDS or not where:
        raise ValueError(f"split spec {spec!r} must be KIND:PATH with KIND one of {SPLIT_KINDS}")
    root = Path(where)
    if not root.exists():
        raise FileNotFoundError(f"split {spec!r}: {root} does not exist")
    if kind == "kitti":
        split_dir = root / "training" if (root / "training" / "velodyne").is_dir() else root
        ids = kitti_frame_ids(split_dir)
        if not ids:
            raise ValueError(f"split {spec!r}: {split_dir}/velodyne holds no .bin scans")
        return [read_kitti(split_dir, i) for i in ids]
    if kind == "av2":
        logs = sorted(
            p.parent for p in root.rglob("annotations.feather") if (p.parent / "sensors" / "lidar").is_dir()
        )
        if not logs:
            raise ValueError(
                f"split {spec!r}: no AV2 log (annotations.feather + sensors/lidar/) under {root}"
            )
        return [read_av2_sweep(log, ts) for log in logs for ts in av2_sweep_timestamps(log)]
    if kind.startswith("av1"):
        logs = av1_logs(root)
        if not logs:
            raise ValueError(f"split {spec!r}: no Argoverse 1 log (lidar/PC_<timestamp_ns>.ply) under {root}")
        part = kind.partition("-")[2] or "all"
        return [read_av1_sweep(log, ts) for log in logs for ts in av1_split_timestamps(log, part)]
    return [read_nuscenes(sweep, root) for sweep in nuscenes_info_sweeps(root)]
