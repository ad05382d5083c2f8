"""Point-cloud wire codec: msgpack header + raw little-endian float32 points, strictly validated.

A ``PointCloudV1`` travels as one msgpack map whose keys are the model's field names and whose ``points``
value is a msgpack ``bin`` of ``num_points * len(fields) * 4`` bytes. Decoding unpacks the map (no pickle,
no ext types, bounded sizes), checks every limit before pydantic sees the message, and views the points
with ``np.frombuffer`` (no copy of the unpacked bytes). Every refusal is a ``CloudRejected`` that names the
field and the limit, and converts into an ``ErrorV1``.

Booleans are refused where integers are expected (``True`` is an ``int`` in Python), and the key is the
authority on the sensor: a payload whose ``sensor_id`` differs from the key's sensor is refused, so one
sensor's publisher cannot speak for another.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import msgpack
import numpy as np
from pydantic import ValidationError

from schemas import ErrorCode, ErrorV1, PointCloudV1

#: What to do with NaN / Inf values: refuse the message, or drop the rows that hold them.
NonFinitePolicy = Literal["reject", "drop"]

_HEADER_LIMIT = 64 * 1024  # strings / arrays / maps in the header are tiny; bounds a hostile payload
_MAX_MAP_ENTRIES = 64  # the header has 9 fields; a bigger map is hostile
_INT_FIELDS = ("schema_version", "stamp_ns", "seq", "num_points")  # where a msgpack bool must be refused
_POINTS_KEY = msgpack.packb("points")


@dataclass(frozen=True)
class CodecLimits:
    """Limits a decoded cloud must respect (the defaults fit any automotive LiDAR with margin)."""

    max_points: int = 2_000_000  # rows per cloud; a 128-beam sensor gives ~260k
    max_bytes: int = 128 * 1024 * 1024  # whole payload, bytes
    nonfinite: NonFinitePolicy = "reject"  # NaN / Inf anywhere in the points


class CloudRejected(ValueError):
    """A message that is not a valid PointCloudV1: what broke (code, field) and the limit it broke."""

    def __init__(self, code: ErrorCode, reason: str, field: str | None = None, limit: str | None = None):
        super().__init__(reason if field is None else f"{field}: {reason}")
        self.code: ErrorCode = code
        self.reason = reason
        self.field = field
        self.limit = limit
        self.seq: int | None = None

    def to_error(
        self, key: str, worker_id: str, sensor_id: str | None = None, stamp_ns: int | None = None
    ) -> ErrorV1:
        """The ErrorV1 a worker publishes for this rejection of a message that arrived on key.

        Raises pydantic's ValidationError if a value does not fit ErrorV1 (callers keep a last resort).
        """
        return ErrorV1(
            worker_id=worker_id,
            stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
            key=key,
            sensor_id=sensor_id,
            seq=self.seq,
            code=self.code,
            field=self.field,
            limit=self.limit,
            reason=self.reason,
        )


@dataclass(frozen=True)
class DecodedCloud:
    """A validated cloud: its header (``msg``, points bytes included) and ``points`` [N, F] float32 view.

    ``points`` is a read-only view of ``msg.points`` unless the non-finite policy dropped rows (then a copy).
    """

    msg: PointCloudV1
    points: np.ndarray


def encode_cloud(
    points: np.ndarray,
    sensor_id: str,
    frame_id: str,
    stamp_ns: int,
    seq: int,
    fields: tuple[str, ...] = ("x", "y", "z", "intensity"),
) -> bytes:
    """msgpack payload of a PointCloudV1 from points [N, F] (converted to little-endian float32).

    The header is validated as a PointCloudV1; the points are copied once, straight into the payload.
    """
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != len(fields):
        raise ValueError(f"points must be [N, {len(fields)}] for fields {fields}, got {pts.shape}")
    header = PointCloudV1(
        sensor_id=sensor_id,
        frame_id=frame_id,
        stamp_ns=stamp_ns,
        seq=seq,
        fields=tuple(fields),
        num_points=len(pts),
        points=b"",  # placeholder: the bytes go in below without a tobytes() copy
    )
    return _pack(header, pts.reshape(-1).view(np.uint8))  # [N * F * 4]


def encode_message(msg: PointCloudV1) -> bytes:
    """msgpack payload of an already built PointCloudV1 (no validation beyond the model's own)."""
    return _pack(msg, msg.points)


def _pack(msg: PointCloudV1, points) -> bytes:
    """The msgpack map of msg's header fields then ``points`` (any C-contiguous buffer) as a bin.

    Byte for byte what ``msgpack.packb`` of the whole map gives (tests/service/test_codec.py), but the
    points are copied once (by the join) instead of three times (tobytes, packer buffer, result).
    """
    head = msgpack.packb(
        {
            "schema_version": msg.schema_version,
            "sensor_id": msg.sensor_id,
            "frame_id": msg.frame_id,
            "stamp_ns": msg.stamp_ns,
            "seq": msg.seq,
            "fields": list(msg.fields),
            "dtype": msg.dtype,
            "num_points": msg.num_points,
        },
        use_bin_type=True,
    )  # a fixmap of 8 entries: 0x88, then the pairs
    n = memoryview(points).nbytes
    if n < 1 << 8:
        bin_header = b"\xc4" + n.to_bytes(1, "big")
    elif n < 1 << 16:
        bin_header = b"\xc5" + n.to_bytes(2, "big")
    elif n < 1 << 32:
        bin_header = b"\xc6" + n.to_bytes(4, "big")
    else:
        raise ValueError(f"points of {n} bytes do not fit a msgpack bin (< 4 GiB)")
    return b"".join((b"\x89", head[1:], _POINTS_KEY, bin_header, points))  # fixmap of 9 entries


def _reject_ext(code: int, data: bytes) -> None:
    raise CloudRejected("decode", f"msgpack extension type {code} is not allowed", limit="no ext types")


def _first_error_field(err: ValidationError) -> tuple[str | None, str]:
    first = err.errors(include_url=False)[0]
    loc = ".".join(str(p) for p in first["loc"]) or None
    return loc, first["msg"]


def decode_cloud(
    payload: bytes, limits: CodecLimits = CodecLimits(), sensor_id: str | None = None
) -> DecodedCloud:
    """Validate and decode one msgpack PointCloudV1 payload; raises CloudRejected naming field and limit.

    sensor_id (the sensor of the key the payload arrived on), when given, must equal the payload's.
    """
    if len(payload) > limits.max_bytes:
        raise CloudRejected(
            "limit", f"payload is {len(payload)} bytes", field="points", limit=f"bytes <= {limits.max_bytes}"
        )
    try:
        raw = msgpack.unpackb(
            payload,
            raw=False,
            use_list=False,
            strict_map_key=True,
            ext_hook=_reject_ext,
            timestamp=0,
            max_bin_len=limits.max_bytes,
            max_str_len=_HEADER_LIMIT,
            max_array_len=_HEADER_LIMIT,
            max_map_len=_MAX_MAP_ENTRIES,
            max_ext_len=0,
        )
    except CloudRejected:
        raise
    except Exception as exc:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise CloudRejected("decode", f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(raw, dict):
        raise CloudRejected("decode", f"expected a msgpack map, got {type(raw).__name__}", limit="map")
    for key, value in raw.items():
        if isinstance(value, msgpack.Timestamp):
            raise CloudRejected("decode", "msgpack timestamp extension is not allowed", field=str(key))
    seq = raw.get("seq")
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None

    def reject(code: ErrorCode, reason: str, field: str | None, limit: str | None = None) -> CloudRejected:
        err = CloudRejected(code, reason, field=field, limit=limit)
        err.seq = seq
        return err

    for name in _INT_FIELDS:
        if isinstance(raw.get(name), bool):
            raise reject("schema", f"{raw[name]} is a boolean, an integer is expected", name, "integer")
    dtype = raw.get("dtype", "float32")
    if dtype != "float32":
        raise reject("dtype", f"dtype {dtype!r} is not supported", "dtype", "dtype == 'float32'")
    num_points = raw.get("num_points")
    if isinstance(num_points, int) and not isinstance(num_points, bool) and num_points > limits.max_points:
        raise reject("limit", f"{num_points} points", "num_points", f"num_points <= {limits.max_points}")
    try:
        msg = PointCloudV1.model_validate(raw)
    except ValidationError as exc:
        field, text = _first_error_field(exc)
        raise reject("schema", text, field) from None

    if sensor_id is not None and msg.sensor_id != sensor_id:
        raise reject(
            "sensor",
            f"payload sensor_id {msg.sensor_id!r} is not the key's sensor {sensor_id!r}",
            "sensor_id",
            f"sensor_id == {sensor_id!r} (the key is the authority)",
        )
    fields = msg.fields
    if len(set(fields)) != len(fields):
        raise reject("schema", f"duplicate column names in {list(fields)}", "fields", "unique names")
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        raise reject("schema", f"missing columns {missing}", "fields", "fields include x, y, z")
    expected = msg.num_points * len(fields) * 4
    if len(msg.points) != expected:
        raise reject(
            "schema",
            f"{len(msg.points)} bytes for {msg.num_points} points x {len(fields)} fields x 4",
            "points",
            f"len(points) == num_points * len(fields) * 4 == {expected}",
        )
    points = np.frombuffer(msg.points, dtype="<f4").reshape(msg.num_points, len(fields))  # [N, F]
    finite = _finite_rows(points)
    if finite is not None:
        if limits.nonfinite == "reject":
            bad = int((~finite).sum())
            raise reject(
                "nonfinite", f"{bad} of {msg.num_points} points hold NaN or Inf", "points", "finite values"
            )
        points = points[finite]  # [N', F]
    return DecodedCloud(msg, points)


def _finite_rows(points: np.ndarray) -> np.ndarray | None:
    """Mask [N] bool of rows without NaN/Inf, or None when every value is finite (the fast common case).

    The common case reads the points twice (min, max: NaN propagates through both, +Inf shows in the max,
    -Inf in the min) and allocates nothing; only a cloud that holds a non-finite value builds the mask.
    """
    if points.size == 0 or (np.isfinite(points.min()) and np.isfinite(points.max())):
        return None
    return np.isfinite(points).all(axis=1)
