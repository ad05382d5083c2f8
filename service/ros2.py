"""ROS 2 over rmw_zenoh: keys, graph tokens, CDR PointCloud2 in, Detection3DArray and DetectedObjects out.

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
``serialize_cdr`` writes. Attachment: rmw_zenoh (Humble >= 0.1.2, Jazzy >= 0.2.4, Kilted, Rolling >= 0.6.0)
attaches, in zenoh-ext serialisation, ``int64 sequence_number`` (from 1 per publisher), ``int64
source_timestamp`` (ns since the epoch) and the 16-byte publisher GID (length-prefixed): 33 bytes, the
"plain" layout. Earlier releases (Humble 0.1.0-0.1.1, Jazzy 0.2.0-0.2.3, Rolling 0.3.0-0.5.x) put each value
after its name as a zenoh-ext string, the "keyed" layout (77 bytes). A subscriber may ignore it (we only
read the sequence number); a publisher must send it in the layout its subscribers parse, because rmw_zenoh's
subscription callback drops any sample whose attachment it cannot read. ``rmw_target`` picks the layout
from the distro and the rmw_zenoh version.

Graph: rmw_zenoh builds the ROS graph only from liveliness tokens (``@ros2_lv/...``: NN for a node, MP for a
publisher, MS for a subscription). An entity's GID is XXH3-128 of its liveliness key string, the low 64 bits
then the high 64 bits, each little-endian (``entity_gid``). The key holds the session's zid and the node and
entity ids, so a new process has new GIDs and its sequence numbers start over without a spurious
MESSAGE_LOST.

Sensor id rule: the topic without its leading and trailing '/', with every '/' replaced by '.':
``/lidar/top`` -> ``lidar.top``. ROS 2 names hold only letters, digits, '_' and '/', so the result always
matches the schemas' sensor_id pattern and the rule is one-to-one (a ROS name never holds a '.').
"""

from __future__ import annotations

import math
import re
import secrets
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
DETECTED_OBJECTS = "autoware_perception_msgs/msg/DetectedObjects"

#: ROS 2 distributions whose rmw_zenoh key layout we know: Humble has no type hashes.
Distro = Literal["humble", "jazzy", "kilted", "rolling"]
DISTROS: tuple[Distro, ...] = ("humble", "jazzy", "kilted", "rolling")

#: rmw_zenoh's attachment: 'plain' (seq, stamp, gid: 33 bytes) or 'keyed' (each value after its name).
AttachmentLayout = Literal["plain", "keyed"]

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

# autoware_perception_msgs (autowarefoundation/autoware_msgs; these field lines are unchanged from 1.1.0 to
# 1.12.0): the five messages of DetectedObjects. The constants do not enter the CDR layout nor the RIHS01
# hash (REP 2011 hashes fields only); they are here for the values we send. Comments are ours.
_AUTOWARE_MSGS = {
    "autoware_perception_msgs/msg/ObjectClassification": """
uint8 UNKNOWN=0
uint8 CAR=1
uint8 TRUCK=2
uint8 BUS=3
uint8 TRAILER=4
uint8 MOTORCYCLE=5
uint8 BICYCLE=6
uint8 PEDESTRIAN=7
uint8 label            # one of the constants above
float32 probability    # in [0, 1]
""",
    "autoware_perception_msgs/msg/Shape": """
uint8 BOUNDING_BOX=0
uint8 CYLINDER=1
uint8 POLYGON=2
uint8 type
geometry_msgs/Polygon footprint    # only for POLYGON
geometry_msgs/Vector3 dimensions   # BOUNDING_BOX: length, width, height, metres
""",
    "autoware_perception_msgs/msg/DetectedObjectKinematics": """
uint8 UNAVAILABLE=0
uint8 SIGN_UNKNOWN=1
uint8 AVAILABLE=2
geometry_msgs/PoseWithCovariance pose_with_covariance
bool has_position_covariance
uint8 orientation_availability
geometry_msgs/TwistWithCovariance twist_with_covariance
bool has_twist
bool has_twist_covariance
""",
    "autoware_perception_msgs/msg/DetectedObject": """
float32 existence_probability
ObjectClassification[] classification
DetectedObjectKinematics kinematics
Shape shape
""",
    "autoware_perception_msgs/msg/DetectedObjects": """
std_msgs/Header header
DetectedObject[] objects
""",
}

#: Autoware's ObjectClassification labels (the constants above) by class name; other names are UNKNOWN.
#: 'cyclist' is BICYCLE and 'motorcyclist' MOTORCYCLE, as Autoware's own LiDAR detectors map them.
AUTOWARE_LABELS: dict[str, int] = {
    "unknown": 0,
    "car": 1,
    "truck": 2,
    "bus": 3,
    "trailer": 4,
    "motorcycle": 5,
    "motorcyclist": 5,
    "bicycle": 6,
    "cyclist": 6,
    "pedestrian": 7,
}

#: DetectedObjectKinematics.orientation_availability values.
ORIENTATION_SIGN_UNKNOWN, ORIENTATION_AVAILABLE = 1, 2


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy types plus vision_msgs and Autoware's DetectedObjects (built once, on first use)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for name, text in {**_VISION_MSGS, **_AUTOWARE_MSGS}.items():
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
# Distro and rmw_zenoh version


#: Per distro: rmw_zenoh_cpp's first release (zenoh 1.x), and its first release with the plain attachment
#: (rmw_zenoh #601: Rolling 0.6.0 and, backported, Jazzy 0.2.4 (#605) and Humble 0.1.2 (#606); Kilted's
#: releases start at 0.6).
_RMW_RELEASES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int]]] = {
    "humble": ((0, 1, 0), (0, 1, 2)),
    "jazzy": ((0, 2, 0), (0, 2, 4)),
    "kilted": ((0, 6, 0), (0, 6, 0)),
    "rolling": ((0, 3, 0), (0, 6, 0)),
}


@dataclass(frozen=True)
class RmwTarget:
    """What the ROS 2 side's rmw_zenoh expects: type hashes in keys (not on Humble) and the attachment layout."""

    distro: Distro
    rmw_zenoh: tuple[int, int, int] | None  # None: a current release
    attachment: AttachmentLayout

    def describe(self) -> str:
        version = "current" if self.rmw_zenoh is None else ".".join(map(str, self.rmw_zenoh))
        hashes = "TypeHashNotSupported" if self.distro == "humble" else "RIHS01"
        return f"{self.distro} (rmw_zenoh {version}: {hashes} keys, {self.attachment} attachment)"


def _version(text: str) -> tuple[int, int, int]:
    parts = text.strip().split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise ValueError(f"rmw_zenoh version {text!r} is not MAJOR.MINOR.PATCH, e.g. 0.2.3")
    major, minor, patch = (int(p) for p in parts)
    return major, minor, patch


def rmw_target(distro: str = "jazzy", rmw_zenoh: str | None = None) -> RmwTarget:
    """The RmwTarget of a ROS 2 distro and (optionally) its rmw_zenoh_cpp version; ValueError in one line.

    No version means a current release of that distro. Versions before a distro's first release (source
    builds from before zenoh 1.0, whose attachment was a zenoh 0.x map) are refused.
    """
    if distro not in _RMW_RELEASES:
        raise ValueError(
            f"ROS 2 distro {distro!r} is not supported: rmw_zenoh is released for {', '.join(DISTROS)}"
        )
    name: Distro = distro  # type: ignore[assignment]  # checked just above
    if rmw_zenoh is None:
        return RmwTarget(name, None, "plain")
    version = _version(rmw_zenoh)
    first, plain = _RMW_RELEASES[distro]
    if version < first:
        raise ValueError(
            f"rmw_zenoh {rmw_zenoh} predates the first {distro} release of rmw_zenoh_cpp "
            f"({'.'.join(map(str, first))}); builds from before zenoh 1.0 are not supported"
        )
    return RmwTarget(name, version, "plain" if version >= plain else "keyed")


# ----------------------------------------------------------------------------------------------------------
# Attachment (rmw_zenoh's AttachmentData, zenoh-ext serialisation)

#: The names the keyed layout puts before each value (zenoh-ext strings: LEB128 length, then UTF-8).
_KEYED_NAMES = (b"sequence_number", b"source_timestamp", b"source_gid")


@dataclass(frozen=True)
class RmwAttachment:
    """What rmw_zenoh attaches to every sample: sequence number, source timestamp (ns), publisher GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(
    sequence_number: int, source_timestamp_ns: int, gid: bytes, layout: AttachmentLayout = "plain"
) -> bytes:
    """Attachment bytes a publisher sends.

    plain: int64 LE, int64 LE, LEB128 length 16, then the 16 GID bytes (33 bytes). keyed: the same values,
    each after its name as a zenoh-ext string ('sequence_number', 'source_timestamp', 'source_gid').
    """
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid is {len(gid)} bytes, rmw_zenoh expects {GID_SIZE}")
    seq, stamp = struct.pack("<q", sequence_number), struct.pack("<q", source_timestamp_ns)
    gid_part = bytes([GID_SIZE]) + bytes(gid)
    if layout == "plain":
        return seq + stamp + gid_part
    if layout != "keyed":
        raise ValueError(f"attachment layout {layout!r} is not 'plain' or 'keyed'")
    return b"".join(
        bytes([len(n)]) + n + v for n, v in zip(_KEYED_NAMES, (seq, stamp, gid_part), strict=True)
    )


def decode_attachment(data: bytes | None) -> RmwAttachment | None:
    """rmw_zenoh's attachment in either layout, or None when absent or in neither (subscribers may ignore it)."""
    if data is None:
        return None
    data = bytes(data)
    if len(data) == 17 + GID_SIZE and data[16] == GID_SIZE:
        seq, stamp = struct.unpack_from("<qq", data, 0)
        return RmwAttachment(seq, stamp, data[17:])
    values, pos = [], 0
    for name, size in zip(_KEYED_NAMES, (8, 8, 1 + GID_SIZE), strict=True):
        head = bytes([len(name)]) + name
        if data[pos : pos + len(head)] != head or len(data) < pos + len(head) + size:
            return None
        pos += len(head)
        values.append(data[pos : pos + size])
        pos += size
    if pos != len(data) or values[2][0] != GID_SIZE:
        return None
    (seq,), (stamp,) = struct.unpack("<q", values[0]), struct.unpack("<q", values[1])
    return RmwAttachment(seq, stamp, values[2][1:])


def entity_gid(liveliness_key: str) -> bytes:
    """rmw_zenoh's GID of an entity: XXH3-128 of its liveliness key, low 64 bits then high 64, each little-endian.

    (rmw_zenoh copies the two uint64 halves of the hash with memcpy, so the bytes are little-endian on the
    little-endian hosts ROS 2 runs on; this is the GID in the attachment and in ``ros2 topic info -v``.)
    """
    import xxhash

    return xxhash.xxh3_128_intdigest(liveliness_key.encode()).to_bytes(GID_SIZE, "little")


def new_node_id() -> int:
    """A node id for this process: random, so a restarted worker's liveliness keys (and GIDs) are new even when
    its zenoh id is fixed by configuration (rmw_zenoh's ids are decimal strings of a size_t)."""
    return secrets.randbelow(2**31)


# ----------------------------------------------------------------------------------------------------------
# Liveliness (rmw_zenoh's graph cache: what makes `ros2 topic list` and `ros2 topic info` see us)

#: rmw QoS policy values as they appear in liveliness keys (rmw/types.h).
RELIABLE, BEST_EFFORT = 1, 2
VOLATILE = 2


def _mangle(name: str) -> str:
    """rmw_zenoh's name mangling in liveliness keys: '/' -> '%', and an empty name is '%'."""
    return name.replace("/", "%") or "%"


def _qos(depth: int, reliability: int | None = None, durability: int | None = None) -> str:
    """rmw_zenoh's QoS chunk: reliability:durability:history,depth:deadline:lifespan:liveliness.

    A field equal to rmw_zenoh's default profile (reliable, volatile, keep-last, infinite durations, automatic
    liveliness) is left empty, as rmw_zenoh writes it; depth is always written (rmw_zenoh's default is 42).
    """
    rel = "" if reliability is None else str(reliability)
    dur = "" if durability is None else str(durability)
    return f"{rel}:{dur}:,{depth}:,:,:,,"


def node_liveliness_key(zid: str, node: str, domain: int = 0, node_id: int = 0, namespace: str = "/") -> str:
    """Liveliness token of a ROS node ('NN'): '@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/%/<ns>/<node>'."""
    _check_domain(domain)
    ns = "%" if namespace in ("", "/") else _mangle(namespace)
    return f"@ros2_lv/{domain}/{zid}/{node_id}/{node_id}/NN/%/{ns}/{node}"


def _endpoint_liveliness_key(
    kind: Literal["MP", "MS"],
    zid: str,
    node: str,
    topic: str,
    msgtype: str,
    domain: int,
    node_id: int,
    entity_id: int,
    namespace: str,
    qos: str,
    distro: Distro,
) -> str:
    _check_domain(domain)
    ns = "%" if namespace in ("", "/") else _mangle(namespace)
    fq_topic = "%" + "%".join(_topic_tokens(topic))
    return (
        f"@ros2_lv/{domain}/{zid}/{node_id}/{entity_id}/{kind}/%/{ns}/{node}/{fq_topic}/"
        f"{dds_type_name(msgtype)}/{type_hash(msgtype, distro)}/{qos}"
    )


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
    return _endpoint_liveliness_key(
        "MP", zid, node, topic, msgtype, domain, node_id, entity_id, namespace, _qos(depth), distro
    )


def subscription_liveliness_key(
    zid: str,
    node: str,
    topic: str,
    msgtype: str = POINTCLOUD2,
    domain: int = 0,
    node_id: int = 0,
    entity_id: int = 2,
    namespace: str = "/",
    depth: int = 5,
    distro: Distro = "jazzy",
) -> str:
    """Liveliness token of a subscription ('MS'), the layout of a publisher's, with QoS best-effort / volatile /
    keep-last(depth) (rclcpp's SensorDataQoS: it matches best-effort and reliable LiDAR publishers alike).

    Durability is written out ('2') rather than left empty: early rmw_zenoh releases read an empty durability
    as transient-local, their default then, and would see a transient-local subscription.
    """
    qos = _qos(depth, reliability=BEST_EFFORT, durability=VOLATILE)
    return _endpoint_liveliness_key(
        "MS", zid, node, topic, msgtype, domain, node_id, entity_id, namespace, qos, distro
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


# ----------------------------------------------------------------------------------------------------------
# Autoware DetectedObjects out


def autoware_label(class_name: str) -> int:
    """Autoware's ObjectClassification label of a class name ('car' -> CAR = 1, 'cyclist' -> BICYCLE = 6)."""
    return AUTOWARE_LABELS.get(class_name.strip().lower(), 0)


def encode_detected_objects(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    frame_id: str,
    stamp_ns: int,
    orientation_availability: int = ORIENTATION_SIGN_UNKNOWN,
) -> bytes:
    """CDR bytes of an autoware_perception_msgs/msg/DetectedObjects: one DetectedObject per box, in order.

    boxes: [M, 7] (x, y, z, l, w, h, yaw), gravity centre, metres and radians, in frame_id; scores: [M];
    labels: [M] int indices into class_names. Each object: existence_probability = score; one
    ObjectClassification (Autoware's label of the class name, probability = score); kinematics with
    pose_with_covariance = box centre and yaw as a quaternion about z (zero covariance,
    has_position_covariance false), the given orientation_availability (SIGN_UNKNOWN when the model's yaw is
    known only up to pi, AVAILABLE for a full heading), zero twist (has_twist false); shape BOUNDING_BOX with
    dimensions (l, w, h) and an empty footprint.
    """
    types = typestore().types
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)  # [M, 7]
    s = np.asarray(scores, dtype=np.float64).reshape(-1)  # [M]
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)  # [M]
    if not len(b) == len(s) == len(lab):
        raise ValueError(f"boxes {len(b)}, scores {len(s)} and labels {len(lab)} differ in length")
    if orientation_availability not in (0, ORIENTATION_SIGN_UNKNOWN, ORIENTATION_AVAILABLE):
        raise ValueError(f"orientation_availability {orientation_availability} is not 0, 1 or 2")
    header = _header(frame_id, stamp_ns)
    geo = {n: types[f"geometry_msgs/msg/{n}"] for n in ("Point", "Quaternion", "Pose", "Vector3", "Twist")}
    pose_cov_t = types["geometry_msgs/msg/PoseWithCovariance"]
    twist_cov_t, polygon_t = (
        types["geometry_msgs/msg/TwistWithCovariance"],
        types["geometry_msgs/msg/Polygon"],
    )
    aw = {n: types[f"autoware_perception_msgs/msg/{n}"] for n in ("ObjectClassification", "Shape")}
    kin_t = types["autoware_perception_msgs/msg/DetectedObjectKinematics"]
    obj_t = types["autoware_perception_msgs/msg/DetectedObject"]
    zero3 = geo["Vector3"](x=0.0, y=0.0, z=0.0)
    still = twist_cov_t(twist=geo["Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36, np.float64))
    label_of = [autoware_label(str(name)) for name in class_names]
    objects = []
    for (x, y, z, length, width, height, yaw), score, label in zip(
        b.tolist(), s.tolist(), lab.tolist(), strict=True
    ):
        pose = geo["Pose"](
            position=geo["Point"](x=x, y=y, z=z),
            orientation=geo["Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        kinematics = kin_t(
            pose_with_covariance=pose_cov_t(pose=pose, covariance=np.zeros(36, dtype=np.float64)),
            has_position_covariance=False,
            orientation_availability=orientation_availability,
            twist_with_covariance=still,
            has_twist=False,
            has_twist_covariance=False,
        )
        shape = aw["Shape"](
            type=0,  # BOUNDING_BOX
            footprint=polygon_t(points=[]),
            dimensions=geo["Vector3"](x=length, y=width, z=height),
        )
        classification = aw["ObjectClassification"](label=label_of[label], probability=score)
        objects.append(
            obj_t(
                existence_probability=score,
                classification=[classification],
                kinematics=kinematics,
                shape=shape,
            )
        )
    msg = types[DETECTED_OBJECTS](header=header, objects=objects)
    return bytes(typestore().serialize_cdr(msg, DETECTED_OBJECTS))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading about +z of a quaternion (yaw of the ZYX Euler angles), in [-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
