"""Plain point files (.npy, .bin) and the helpers every reader shares: canonical frame, intensity, pickles.

Every reader moves points and boxes from the file's frame into the canonical frame of docs/ARCHITECTURE.md Sec. 3
(x forward, y left, z up, ground at z = 0 below the sensor) with one 4 x 4 transform,
``canonical_from_sensor``, and keeps that transform in the returned ``Frame`` so detections can be
reported back in the file's frame with ``Detections.transformed(frame.sensor_from_canonical)``.
"""

from __future__ import annotations

import importlib
import pickle
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fsd.data.calibrate import CalibrationWarning, MountConfig, detect_intensity_scale, estimate_mount
from fsd.structures import BOX_DIM, Frame

#: How a caller sets the mounting: metres of sensor height above the ground (added to z), or "auto" to
#: estimate the ground plane (height, roll, pitch) from the cloud with ``fsd.data.calibrate.estimate_mount``.
GroundOffset = float | Literal["auto"]


def z_offset_transform(ground_z_offset: float, yaw: float = 0.0) -> np.ndarray:
    """Canonical-from-sensor transform [4, 4] float64: rotate by ``yaw`` about z, then lift by the offset.

    ``yaw`` of exactly +-pi/2 or pi gives an exact 0/1 rotation matrix, so points and box counts are unchanged
    by floating-point rounding of cos/sin.
    """
    quarter = yaw / (np.pi / 2)
    if abs(quarter - round(quarter)) < 1e-12:
        c, s = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(round(quarter)) % 4]
    else:
        c, s = float(np.cos(yaw)), float(np.sin(yaw))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[2, 3] = float(ground_z_offset)
    return out


def estimate_ground_z(points: np.ndarray, r_min: float = 5.0, r_max: float = 15.0) -> float:
    """Ground height (metres, in the points' frame) below the sensor: z of the fitted ground plane at x = y = 0.

    points: [N, >=3]. The plane is ``estimate_mount``'s on the ring [r_min, r_max] m. Raises ValueError
    with the estimator's reason when the ring shows no ground below the sensor.
    """
    est = estimate_mount(points, replace(MountConfig(), r_min=r_min, r_max=r_max, tilt_limit_deg=90.0))
    if not est.ok:
        raise ValueError(f"cannot estimate the ground: {est.reason}")
    return -est.height / float(np.cos(est.roll) * np.cos(est.pitch))


def resolve_mount(ground_z_offset: GroundOffset | None, default: float, points: np.ndarray) -> np.ndarray:
    """Canonical-from-sensor [4, 4] of a level mount or an estimated one, before any turn about z.

    ``ground_z_offset``: metres of sensor height (a z lift), None for ``default`` metres, or "auto" to
    estimate the ground plane from ``points`` [N, >=3] (sensor frame) with ``estimate_mount``: levelling
    rotation plus lift. When the estimate fails (no ground in view, plane above the sensor, tilt beyond
    the limit) a ``CalibrationWarning`` names the reason and the ``default`` lift is used instead.
    """
    if ground_z_offset is None:
        return z_offset_transform(default)
    if isinstance(ground_z_offset, str):
        if ground_z_offset != "auto":
            raise ValueError(f"ground_z_offset must be a number of metres or 'auto', got {ground_z_offset!r}")
        est = estimate_mount(points)
        if est.ok:
            return est.canonical_from_sensor
        warnings.warn(
            f"ground_z_offset='auto': {est.reason}; using a level mount {default:g} m above the ground",
            CalibrationWarning,
            stacklevel=3,
        )
        return z_offset_transform(default)
    return z_offset_transform(float(ground_z_offset))


def normalise_intensity(values: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Intensity [N] to float32 in [0, 1]: divided by ``scale``, or by an automatic scale when None.

    The automatic scale (``detect_intensity_scale``) is 1 when every value is <= 1, 255 when every value
    is <= 255 (8-bit drivers), 65535 when every value is <= 65535 (16-bit drivers), else the cloud's own
    maximum. Non-finite values become 0; the result is clipped to [0, 1].
    """
    v = np.asarray(values, dtype=np.float64)
    v = np.where(np.isfinite(v), v, 0.0)
    if scale is None:
        scale = detect_intensity_scale(v)
    if scale <= 0:
        raise ValueError(f"intensity scale must be > 0, got {scale}")
    return np.clip(v / scale, 0.0, 1.0).astype(np.float32)


def make_frame(
    points_sensor: np.ndarray,
    boxes_sensor: np.ndarray,
    labels: np.ndarray,
    canonical_from_sensor: np.ndarray,
    name: str,
    num_points: np.ndarray | None = None,
) -> Frame:
    """Build a canonical ``Frame`` from points [N, >=4] (intensity already in [0, 1]) and boxes [M, 7] in
    the file's frame, moved by ``canonical_from_sensor`` [4, 4]."""
    from fsd.structures import transform_boxes, transform_points

    pts = np.asarray(points_sensor, dtype=np.float32)
    boxes = np.asarray(boxes_sensor, dtype=np.float64).reshape(-1, BOX_DIM)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(labels) != len(boxes):
        raise ValueError(f"{name}: {len(boxes)} boxes but {len(labels)} labels")
    if num_points is not None:
        num_points = np.asarray(num_points, dtype=np.int64).reshape(-1)
        if len(num_points) != len(boxes):
            raise ValueError(f"{name}: {len(boxes)} boxes but {len(num_points)} point counts")
    tf = np.asarray(canonical_from_sensor, dtype=np.float64)
    return Frame(
        points=transform_points(pts, tf),
        boxes=transform_boxes(boxes, tf).astype(np.float32),
        labels=labels,
        name=name,
        num_points=num_points,
        canonical_from_sensor=tf,
    )


def points_to_frame(
    data: np.ndarray,
    name: str,
    columns: tuple[int, int, int, int | None] = (0, 1, 2, 3),
    intensity_scale: float | None = None,
    ground_z_offset: GroundOffset | None = None,
) -> Frame:
    """An unlabelled canonical ``Frame`` from a numeric table [N, C] whose ``columns`` hold x, y, z, intensity.

    The intensity column may be None (then 0). Rows with non-finite x, y or z (no-return pixels of
    organised clouds) are dropped. The default ground offset is 0 (the file's z is kept); "auto" estimates
    the mount from the cloud (``resolve_mount``).
    """
    data = np.asarray(data)
    if data.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D point table [N, C], got shape {data.shape}")
    need = max(c for c in columns if c is not None)
    if data.shape[1] <= need:
        raise ValueError(
            f"{name}: point table has {data.shape[1]} columns, columns={columns} needs {need + 1}"
        )
    xyz = data[:, list(columns[:3])].astype(np.float64)  # [N, 3]
    keep = np.isfinite(xyz).all(axis=1)
    xyz = xyz[keep]
    if columns[3] is None:
        inten = np.zeros(len(xyz), np.float32)
    else:
        inten = normalise_intensity(data[keep, columns[3]], intensity_scale)
    pts = np.concatenate([xyz.astype(np.float32), inten[:, None]], axis=1)  # [N, 4]
    mount = resolve_mount(ground_z_offset, 0.0, pts)
    return make_frame(pts, np.zeros((0, BOX_DIM)), np.zeros(0, np.int64), mount, name)


def _existing_file(path: Path) -> Path:
    """path as a Path, or FileNotFoundError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such point file: {path}")
    return path


def read_npy(
    path: Path,
    columns: tuple[int, int, int, int | None] = (0, 1, 2, 3),
    intensity_scale: float | None = None,
    ground_z_offset: GroundOffset | None = None,
) -> Frame:
    """A ``.npy`` point array [N, >=3] as an unlabelled canonical Frame (no intensity column -> 0)."""
    path = _existing_file(path)
    data = np.load(path, allow_pickle=False)
    if data.ndim != 2 or data.shape[1] < 3:
        raise ValueError(f"{path}: expected an array [N, >=3], got shape {data.shape}")
    if data.shape[1] == 3 and columns == (0, 1, 2, 3):
        columns = (0, 1, 2, None)
    return points_to_frame(data, path.stem, columns, intensity_scale, ground_z_offset)


def read_bin(
    path: Path,
    num_columns: int = 4,
    dtype: str = "<f4",
    columns: tuple[int, int, int, int | None] = (0, 1, 2, 3),
    intensity_scale: float | None = None,
    ground_z_offset: GroundOffset | None = None,
) -> Frame:
    """A raw headerless ``.bin`` of ``num_columns`` values per point (little-endian float32 by default)."""
    path = _existing_file(path)
    flat = np.fromfile(path, dtype=np.dtype(dtype))
    if num_columns < 3 or len(flat) % num_columns:
        raise ValueError(
            f"{path}: {len(flat)} {np.dtype(dtype).name} values do not split into rows of {num_columns} columns"
        )
    return points_to_frame(
        flat.reshape(-1, num_columns), path.stem, columns, intensity_scale, ground_z_offset
    )


# --- pickles -------------------------------------------------------------------------------------------

_PICKLE_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # how protocol-2 pickles store bytes
}


class _InfoUnpickler(pickle.Unpickler):
    """Unpickler that only builds numpy arrays, numpy scalars and plain containers."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _PICKLE_ALLOWED:
            raise pickle.UnpicklingError(
                f"info pickles may hold only numpy arrays and builtins, not {module}.{name}"
            )
        if module.startswith("numpy.core"):
            try:  # numpy >= 2 moved numpy.core to numpy._core
                importlib.import_module("numpy._core.multiarray")
                module = "numpy._core" + module[len("numpy.core") :]
            except ImportError:
                pass
        return super().find_class(module, name)


def load_info_pickle(path: Path) -> Any:
    """Load an OpenPCDet / mmdet3d info pickle without running arbitrary code (numpy + builtins only)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such info pickle: {path}")
    with path.open("rb") as f:
        try:
            return _InfoUnpickler(f).load()
        except (pickle.UnpicklingError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable info pickle ({exc})") from exc
