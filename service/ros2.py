"""ROS 2 message layer over rmw_zenoh: key expressions, CDR PointCloud2 in, vision_msgs Detection3DArray out.

Pure functions, no zenoh session: the worker owns the transport (docs/ARCHITECTURE.md §4.1) and calls these.
Everything here was checked against rmw_zenoh's sources and the rosbags package; docs/ROS2.md says which
facts are checked and which are not.

Key layout (rmw_zenoh, ``TopicInfo`` in ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``)::

    <domain>/<topic without leading or trailing '/'>/<pkg>::msg::dds_::<Type>_/<type hash>
    0/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198cabf7da3796ae6fe19c4cb3bdd35...

The type hash is ``RIHS01_<64 hex>`` (REP 2011) on Iron and later and the literal ``TypeHashNotSupported``
on Humble; rosbags computes RIHS01 from the message definitions (``Typestore.hash_rihs01``). Subscriptions
use ``*`` for the hash so any distro's publisher matches; publications need the exact hash, because an
rmw_zenoh subscriber declares its own concrete key.

Payload: the plain CDR bytes of the message (4-byte encapsulation header, then the body) -- what rosbags'
``serialize_cdr`` writes. Attachment: rmw_zenoh (Jazzy >= 0.2.4, Kilted, Rolling >= 0.6.0) attaches, in
zenoh-ext serialisation, ``int64 sequence_number`` (from 1 per publisher), ``int64 source_timestamp``
(ns since the epoch) and the 16-byte publisher GID (length-prefixed). A subscriber may ignore it (we only
read the sequence number); a publisher must send it, because rmw_zenoh's subscription callback drops any
sample without an attachment ("Unable to obtain attachment").

Sensor id rule: the topic without its leading and trailing '/', with every '/' replaced by '.':
``/lidar/top`` -> ``lidar.top``. ROS 2 names hold only letters, digits, '_' and '/', so the result always
matches the schemas' sensor_id pattern and the rule is one-to-one (a ROS name never holds a '.').
"""

from __future__ import annotations

import hashlib
import math
import re
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import ValidationError

from schemas import PointCloudV1
from service.codec import CloudRejected, CodecLimits, DecodedCloud

if TYPE_CHECKING:
    from collections.abc import Sequence

    from rosbags.typesys.store import Typestore

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"

#: ROS 2 distributions whose rmw_zenoh key layout we know: Humble has no type hashes.
Distro = Literal["humble", "jazzy", "kilted", "rolling"]

#: The hash chunk rmw_zenoh puts in keys on Humble (rosidl there has no type hashes).
HUMBLE_TYPE_HASH = "TypeHashNotSupported"

#: Size of the publisher GID in rmw_zenoh's attachment (RMW_GID_STORAGE_SIZE on Jazzy and later).
GID_SIZE = 16

#: sensor_msgs/msg/PointField datatype constants -> numpy type codes (byte order added per message).
_POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

#: One ROS 2 name token: letters, digits, '_'; not starting with a digit (rcl's topic name rules).
_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

# vision_msgs 4.x (ros-perception/vision_msgs, branch ros2): field lines of the five messages we send.
# Only the fields (names, types, order) enter the CDR layout and the RIHS01 hash; comments are ours.
_VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": """
string class_id      # class name, e.g. 'car'
float64 score        # confidence in [0, 1]
""",
    "vision_msgs/msg/ObjectHypothesisWithPose": """
vision_msgs/ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
""",
    "vision_msgs/msg/BoundingBox3D": """
geometry_msgs/Pose center     # box centre and orientation
geometry_msgs/Vector3 size    # full extents along the box axes, metres
""",
    "vision_msgs/msg/Detection3D": """
std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox3D bbox
string id
""",
    "vision_msgs/msg/Detection3DArray": """
std_msgs/Header header
Detection3D[] detections
""",
}


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy types plus vision_msgs (built once, on first use: no import-time work)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in _VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# ----------------------------------------------------------------------------------------------------------
# Names and keys


def _topic_tokens(topic: str) -> list[str]:
    """Tokens of a ROS 2 topic name ('/lidar/top' -> ['lidar', 'top']); ValueError naming the rule broken."""
    tokens = topic.strip("/").split("/")
    if not topic.strip("/"):
        raise ValueError(f"topic {topic!r} is empty")
    for token in tokens:
        if not _TOKEN.match(token):
            raise ValueError(
                f"topic {topic!r}: token {token!r} is not a ROS 2 name token "
                "(letters, digits and '_', not starting with a digit, no empty tokens)"
            )
    return tokens


def sensor_id_from_topic(topic: str) -> str:
    """Sensor id of a ROS 2 topic: '/lidar/top' -> 'lidar.top' (strip '/', then '/' -> '.')."""
    sensor_id = ".".join(_topic_tokens(topic))
    if len(sensor_id) > 128:
        raise ValueError(f"topic {topic!r} gives a sensor id of {len(sensor_id)} characters (limit 128)")
    return sensor_id


def dds_type_name(msgtype: str) -> str:
    """rmw_zenoh's type chunk: 'sensor_msgs/msg/PointCloud2' -> 'sensor_msgs::msg::dds_::PointCloud2_'."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"message type {msgtype!r} is not of the form 'pkg/msg/Type'")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def msgtype_from_dds(dds_name: str) -> str:
    """Inverse of dds_type_name: 'sensor_msgs::msg::dds_::PointCloud2_' -> 'sensor_msgs/msg/PointCloud2'."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        raise ValueError(f"{dds_name!r} is not an rmw_zenoh type name '<pkg>::msg::dds_::<Type>_'")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def type_hash(msgtype: str, distro: Distro = "jazzy") -> str:
    """The hash chunk of a key: RIHS01_<64 hex> from rosbags, or 'TypeHashNotSupported' on Humble."""
    if distro == "humble":
        return HUMBLE_TYPE_HASH
    return typestore().hash_rihs01(msgtype)


def _check_domain(domain: int) -> None:
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= 232:
        raise ValueError(f"ROS domain id {domain!r} is not an integer in [0, 232]")


def subscription_key(topic: str, msgtype: str = POINTCLOUD2, domain: int = 0) -> str:
    """Key expression matching every rmw_zenoh publisher of topic: '0/lidar/top/sensor_msgs::...::PointCloud2_/*'."""
    _check_domain(domain)
    return f"{domain}/{'/'.join(_topic_tokens(topic))}/{dds_type_name(msgtype)}/*"


def publication_key(
    topic: str, msgtype: str = DETECTION3D_ARRAY, domain: int = 0, distro: Distro = "jazzy"
) -> str:
    """Concrete key an rmw_zenoh subscriber of topic listens on, e.g. '0/fsd/detections/vision_msgs::msg::dds_::Detection3DArray_/RIHS01_793f...'."""
    _check_domain(domain)
    return f"{domain}/{'/'.join(_topic_tokens(topic))}/{dds_type_name(msgtype)}/{type_hash(msgtype, distro)}"


@dataclass(frozen=True)
class RosKey:
    """The parts of an rmw_zenoh data key: domain id, topic ('/lidar/top'), message type and hash chunk."""

    domain: int
    topic: str
    msgtype: str
    type_hash: str


def parse_key(key: str) -> RosKey:
    """Split a concrete rmw_zenoh data key (e.g. a sample's key) into its parts; ValueError if it is not one."""
    chunks = str(key).split("/")
    if len(chunks) < 4 or not chunks[0].isdigit():
        raise ValueError(f"key {key!r} is not '<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<hash>'")
    return RosKey(
        domain=int(chunks[0]),
        topic="/" + "/".join(chunks[1:-2]),
        msgtype=msgtype_from_dds(chunks[-2]),
        type_hash=chunks[-1],
    )


# ----------------------------------------------------------------------------------------------------------
# Attachment (rmw_zenoh's AttachmentData, zenoh-ext serialisation)


@dataclass(frozen=True)
class RmwAttachment:
    """What rmw_zenoh attaches to every sample: sequence number, source timestamp (ns), publisher GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """Attachment bytes a publisher sends: int64 LE, int64 LE, LEB128 length 16, then the 16 GID bytes."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid is {len(gid)} bytes, rmw_zenoh expects {GID_SIZE}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_SIZE) + bytes(gid)


def decode_attachment(data: bytes | None) -> RmwAttachment | None:
    """rmw_zenoh's attachment, or None when absent or not in the current layout (subscribers may ignore it)."""
    if data is None or len(data) != 17 + GID_SIZE or data[16] != GID_SIZE:
        return None
    seq, stamp = struct.unpack_from("<qq", data, 0)
    return RmwAttachment(seq, stamp, bytes(data[17:]))


def publisher_gid(name: str) -> bytes:
    """A stable 16-byte GID for one of our publishers (rmw_zenoh hashes its liveliness key; any unique value works)."""
    return hashlib.blake2b(name.encode(), digest_size=GID_SIZE).digest()


# ----------------------------------------------------------------------------------------------------------
# Liveliness (rmw_zenoh's graph cache: what makes `ros2 topic list` see a publisher)


def _mangle(name: str) -> str:
    """rmw_zenoh's name mangling in liveliness keys: '/' -> '%', and an empty name is '%'."""
    return name.replace("/", "%") or "%"


def node_liveliness_key(zid: str, node: str, domain: int = 0, node_id: int = 0, namespace: str = "/") -> str:
    """Liveliness token of a ROS node ('NN'): '@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/%/<ns>/<node>'."""
    _check_domain(domain)
    ns = "%" if namespace in ("", "/") else _mangle(namespace)
    return f"@ros2_lv/{domain}/{zid}/{node_id}/{node_id}/NN/%/{ns}/{node}"


def publisher_liveliness_key(
    zid: str,
    node: str,
    topic: str,
    msgtype: str = DETECTION3D_ARRAY,
    domain: int = 0,
    node_id: int = 0,
    entity_id: int = 1,
    namespace: str = "/",
    depth: int = 1,
    distro: Distro = "jazzy",
) -> str:
    """Liveliness token of a publisher ('MP') with QoS reliable / volatile / keep-last(depth).

    Layout: '@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>',
    names mangled ('/' -> '%'), QoS fields left empty where they equal rmw's default profile.
    """
    _check_domain(domain)
    ns = "%" if namespace in ("", "/") else _mangle(namespace)
    fq_topic = "%" + "%".join(_topic_tokens(topic))
    qos = f"::,{depth}:,:,:,,"  # reliability, durability, history default; depth; deadline, lifespan, liveliness
    return (
        f"@ros2_lv/{domain}/{zid}/{node_id}/{entity_id}/MP/%/{ns}/{node}/{fq_topic}/"
        f"{dds_type_name(msgtype)}/{type_hash(msgtype, distro)}/{qos}"
    )


# ----------------------------------------------------------------------------------------------------------
# PointCloud2 in


@dataclass(frozen=True)
class RosCloud:
    """A decoded sensor_msgs/msg/PointCloud2.

    points: [N, 4] float32, columns x, y, z (metres, in frame_id) and intensity (raw value of the message's
    intensity field cast to float32, 0 when it has none). A read-only view of the CDR payload when the
    layout is already packed little-endian float32 x, y, z, intensity (16-byte points, no row padding, dense);
    a copy otherwise. stamp_ns: header stamp, nanoseconds since the epoch. num_dropped: non-finite points
    removed (only when the message is not dense or the policy is 'drop').
    """

    points: np.ndarray
    frame_id: str
    stamp_ns: int
    width: int
    height: int
    is_dense: bool
    num_dropped: int


def _reject(code: Any, reason: str, field: str, limit: str | None = None) -> CloudRejected:
    return CloudRejected(code, reason, field=field, limit=limit)


#: Points per strided pass: the chunk's bytes (16k x point_step) stay in cache across the 3-4 field passes.
_CHUNK = 16384


def _gather(
    data: np.ndarray,
    height: int,
    width: int,
    row_step: int,
    point_step: int,
    columns: list[tuple[str, int, int]],
) -> np.ndarray:
    """Copy fields (numpy format with byte order, byte offset in a point, output column) into [H*W, 4] float32.

    Each field is one strided view of data, cast and byte-swapped on assignment; the work goes in chunks of
    _CHUNK points so that every byte of data is fetched from memory once rather than once per field.
    """
    out = np.empty((height * width, 4), dtype=np.float32)  # [N, 4]
    # rows without padding are one long row; padded rows (row_step > width * point_step) go one by one
    rows, per_row = (1, height * width) if row_step == width * point_step else (height, width)
    for row in range(rows):
        for start in range(0, per_row, _CHUNK):
            stop = min(per_row, start + _CHUNK)
            base = row * row_step + start * point_step
            first = row * per_row
            for fmt, offset, col in columns:
                view = np.ndarray(
                    (stop - start,), dtype=fmt, buffer=data, offset=base + offset, strides=(point_step,)
                )  # [n] one field of this chunk
                out[first + start : first + stop, col] = view
    return out


def decode_pointcloud2(
    payload: bytes | bytearray | memoryview,
    limits: CodecLimits = CodecLimits(),
    intensity_field: str = "intensity",
) -> RosCloud:
    """Decode CDR bytes of a sensor_msgs/msg/PointCloud2 into points [N, 4] float32, frame_id and stamp.

    Raises CloudRejected (a ValueError) naming the field and the limit: 'decode' for bytes that are not
    CDR of a PointCloud2, 'schema' for missing x/y/z or inconsistent sizes, 'dtype' for unusable datatypes,
    'limit' for too many points or bytes, 'nonfinite' for NaN/Inf in a dense cloud under the reject policy.
    Fields other than x, y, z and intensity_field are ignored; x, y, z must be FLOAT32 or FLOAT64 (integer
    coordinates are scaled fixed point in the drivers that use them, so they are refused, not guessed);
    intensity may be any numeric datatype. Points of a cloud with is_dense false that hold NaN/Inf are dropped.
    """
    if len(payload) > limits.max_bytes:
        raise _reject("limit", f"payload is {len(payload)} bytes", "data", f"bytes <= {limits.max_bytes}")
    try:
        msg: Any = typestore().deserialize_cdr(memoryview(payload), POINTCLOUD2)  # no copy of the data
    except Exception as exc:  # rosbags raises SerdeError, struct.error, IndexError, UnicodeDecodeError, ...
        raise CloudRejected("decode", f"not CDR of {POINTCLOUD2}: {type(exc).__name__}: {exc}") from None

    stamp = msg.header.stamp
    if stamp.sec < 0 or not 0 <= stamp.nanosec < 1_000_000_000:
        raise _reject(
            "schema", f"stamp {stamp.sec} s {stamp.nanosec} ns", "header.stamp", "sec >= 0, nanosec < 1e9"
        )
    stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    num_points = height * width
    if num_points > limits.max_points:
        raise _reject(
            "limit", f"{width} x {height} points", "width", f"width * height <= {limits.max_points}"
        )

    wanted = ("x", "y", "z", intensity_field)
    found: dict[str, Any] = {}
    for pf in msg.fields:
        if pf.name in wanted:
            if pf.name in found:
                raise _reject("schema", f"PointField {pf.name!r} appears twice", "fields", "unique names")
            found[pf.name] = pf
    missing = [name for name in ("x", "y", "z") if name not in found]
    if missing:
        raise _reject("schema", f"missing PointField {missing}", "fields", "fields include x, y, z")

    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in wanted:
        pf = found.get(name)
        if pf is None:
            continue
        code = _POINTFIELD_TYPES.get(int(pf.datatype))
        if code is None or (name != intensity_field and code not in ("f4", "f8")):
            limit = "FLOAT32 (7) or FLOAT64 (8)" if name != intensity_field else "a PointField datatype 1..8"
            raise _reject("dtype", f"datatype {pf.datatype}", f"fields.{name}.datatype", limit)
        if pf.count < 1:
            raise _reject("schema", f"count {pf.count}", f"fields.{name}.count", "count >= 1")
        size = int(code[1])
        if pf.offset + size > point_step:
            raise _reject(
                "schema",
                f"offset {pf.offset} + {size} bytes exceeds point_step {point_step}",
                f"fields.{name}.offset",
                "offset + size <= point_step",
            )
        names.append(name)
        formats.append(order + code)
        offsets.append(int(pf.offset))

    data = msg.data  # [row_step * height] uint8, a view into payload (rosbags does not copy)
    if num_points and row_step < width * point_step:
        raise _reject(
            "schema",
            f"row_step {row_step} < width {width} * point_step {point_step}",
            "row_step",
            "row_step >= width * point_step",
        )
    if len(data) != row_step * height:
        raise _reject(
            "schema",
            f"{len(data)} bytes for row_step {row_step} x height {height}",
            "data",
            f"len(data) == row_step * height == {row_step * height}",
        )

    packed = (
        not msg.is_bigendian
        and names == ["x", "y", "z", intensity_field]
        and formats == ["<f4"] * 4
        and offsets == [0, 4, 8, 12]
        and point_step == 16
        and row_step == 16 * width
    )
    if num_points == 0:
        points = np.zeros((0, 4), dtype=np.float32)
    elif packed:
        points = data.view("<f4").reshape(num_points, 4)  # [N, 4] zero-copy
    else:
        columns = [
            (fmt, offset, wanted.index(name))
            for name, fmt, offset in zip(names, formats, offsets, strict=True)
        ]
        points = _gather(data, height, width, row_step, point_step, columns)  # [N, 4]
        if intensity_field not in found:
            points[:, 3] = 0.0

    num_dropped = 0
    finite = np.isfinite(points)  # [N, 4]
    if not finite.all():
        keep = finite.all(axis=1)  # [N]
        if msg.is_dense and limits.nonfinite == "reject":
            bad = int((~keep).sum())
            raise _reject(
                "nonfinite",
                f"{bad} of {num_points} points hold NaN or Inf",
                "data",
                "finite values (is_dense)",
            )
        points = points[keep]  # [N', 4]
        num_dropped = num_points - len(points)
    return RosCloud(
        points, str(msg.header.frame_id), stamp_ns, width, height, bool(msg.is_dense), num_dropped
    )


def decoded_cloud(cloud: RosCloud, sensor_id: str, seq: int) -> DecodedCloud:
    """The DecodedCloud the worker's pipeline takes (PointCloudV1 header + points [N, 4] view); one copy.

    Raises CloudRejected('schema') when a header value does not fit PointCloudV1 (e.g. empty frame_id).
    """
    raw = np.ascontiguousarray(cloud.points, dtype="<f4").tobytes()
    try:
        msg = PointCloudV1(
            sensor_id=sensor_id,
            frame_id=cloud.frame_id,
            stamp_ns=cloud.stamp_ns,
            seq=seq,
            fields=("x", "y", "z", "intensity"),
            num_points=len(cloud.points),
            points=raw,
        )
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in first["loc"])
        ros_field = {"frame_id": "header.frame_id", "stamp_ns": "header.stamp"}.get(field, field)
        raise CloudRejected("schema", first["msg"], field=ros_field) from None
    return DecodedCloud(msg, np.frombuffer(msg.points, dtype="<f4").reshape(-1, 4))


# ----------------------------------------------------------------------------------------------------------
# Detection3DArray out


def _header(frame_id: str, stamp_ns: int) -> Any:
    types = typestore().types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    if not 0 <= sec < 2**31:
        raise ValueError(f"stamp_ns {stamp_ns} does not fit builtin_interfaces/Time (int32 seconds)")
    time_msg = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=time_msg, frame_id=frame_id)


def encode_detection3d_array(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    frame_id: str,
    stamp_ns: int,
) -> bytes:
    """CDR bytes of a vision_msgs/msg/Detection3DArray: one Detection3D per box, in the given order.

    boxes: [M, 7] (x, y, z, l, w, h, yaw), gravity centre, metres and radians, in frame_id; scores: [M];
    labels: [M] int indices into class_names. Each detection has the array's header, one hypothesis
    (class_id = class name, score) whose pose is the box centre with yaw as a quaternion about z (zero
    covariance), bbox.center = that pose, bbox.size = (l, w, h), and an empty id.
    """
    types = typestore().types
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)  # [M, 7]
    s = np.asarray(scores, dtype=np.float64).reshape(-1)  # [M]
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)  # [M]
    if not len(b) == len(s) == len(lab):
        raise ValueError(f"boxes {len(b)}, scores {len(s)} and labels {len(lab)} differ in length")
    header = _header(frame_id, stamp_ns)
    point_t, quat_t, pose_t = (types[f"geometry_msgs/msg/{n}"] for n in ("Point", "Quaternion", "Pose"))
    pose_cov_t, vec_t = types["geometry_msgs/msg/PoseWithCovariance"], types["geometry_msgs/msg/Vector3"]
    hyp_t = types["vision_msgs/msg/ObjectHypothesis"]
    hyp_pose_t = types["vision_msgs/msg/ObjectHypothesisWithPose"]
    bbox_t, det_t = types["vision_msgs/msg/BoundingBox3D"], types["vision_msgs/msg/Detection3D"]
    detections = []
    for (x, y, z, length, width, height, yaw), score, label in zip(
        b.tolist(), s.tolist(), lab.tolist(), strict=True
    ):
        pose = pose_t(
            position=point_t(x=x, y=y, z=z),
            orientation=quat_t(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        hypothesis = hyp_pose_t(
            hypothesis=hyp_t(class_id=str(class_names[label]), score=score),
            pose=pose_cov_t(pose=pose, covariance=np.zeros(36, dtype=np.float64)),
        )
        bbox = bbox_t(center=pose, size=vec_t(x=length, y=width, z=height))
        detections.append(det_t(header=header, results=[hypothesis], bbox=bbox, id=""))
    msg = types[DETECTION3D_ARRAY](header=header, detections=detections)
    return bytes(typestore().serialize_cdr(msg, DETECTION3D_ARRAY))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading about +z of a quaternion (yaw of the ZYX Euler angles), in [-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
