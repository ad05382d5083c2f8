"""rmw_zenoh's graph and distro facts in service/ros2.py, and the Autoware DetectedObjects output.

- GIDs: XXH3-128 of the liveliness key, low 64 bits then high 64 bits, little-endian (rmw_zenoh's Entity).
- Subscription tokens (MS): the layout rmw_zenoh's graph cache parses, with a QoS it reads as best-effort.
- Distros: the keys and attachment layout for each ROS 2 distro and rmw_zenoh version; refusals in one line.
- DetectedObjects: CDR round trip through rosbags, and its RIHS01 hash recomputed here from the .msg field
  lines by an implementation of REP 2011 written for this test (checked first on two hashes published
  upstream: PointCloud2's and Detection3DArray's).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct

import numpy as np
import pytest

from service import ros2

STAMP_NS = 1_700_000_000_123_456_789
ZID = "abcdef0123456789abcdef0123456789"


# ------------------------------------------------------------------------------------------------- GIDs


def test_gid_is_xxh3_128_of_the_liveliness_key_low_half_first() -> None:
    xxhash = pytest.importorskip("xxhash")
    # xxHash's reference value of XXH3-128 over no input (seed 0): high 0x99AA06D3014798D8, low 0x6001C324468D497F
    assert ros2.entity_gid("") == struct.pack("<QQ", 0x6001C324468D497F, 0x99AA06D3014798D8)
    key = ros2.publisher_liveliness_key(ZID, "fsd_w", "/fsd/detections", node_id=7, entity_id=9)
    digest = xxhash.xxh3_128(key.encode()).digest()  # canonical form: big-endian, high half first
    high, low = struct.unpack(">QQ", digest)
    assert ros2.entity_gid(key) == struct.pack("<QQ", low, high)
    # another node id or entity id (a restarted worker, another output) is another GID
    other = ros2.publisher_liveliness_key(ZID, "fsd_w", "/fsd/detections", node_id=8, entity_id=9)
    assert ros2.entity_gid(other) != ros2.entity_gid(key)
    ids = {ros2.new_node_id() for _ in range(50)}
    assert len(ids) > 45 and all(0 <= i < 2**31 for i in ids)


# ------------------------------------------------------------------------------------------ attachments


def test_keyed_attachment_is_the_layout_before_rmw_zenoh_0_2_4() -> None:
    zenoh_ext = pytest.importorskip("zenoh.ext")
    gid = ros2.entity_gid("k")
    keyed = ros2.encode_attachment(7, STAMP_NS, gid, "keyed")
    reference = zenoh_ext.z_serialize(
        (
            "sequence_number",
            zenoh_ext.Int64(7),
            "source_timestamp",
            zenoh_ext.Int64(STAMP_NS),
            "source_gid",
            gid,
        )
    ).to_bytes()
    assert keyed == reference and len(keyed) == 77
    plain = ros2.encode_attachment(7, STAMP_NS, gid)
    assert len(plain) == 33
    expected = ros2.RmwAttachment(7, STAMP_NS, gid)
    assert ros2.decode_attachment(keyed) == ros2.decode_attachment(plain) == expected
    for broken in (keyed[:-1], keyed + b"\x00", keyed.replace(b"source_gid", b"source_gud"), plain[:-1]):
        assert ros2.decode_attachment(broken) is None
    with pytest.raises(ValueError, match="layout"):
        ros2.encode_attachment(1, 0, gid, "map")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ distros


@pytest.mark.parametrize(
    ("distro", "version", "attachment"),
    [
        ("jazzy", None, "plain"),
        ("jazzy", "0.2.4", "plain"),
        ("jazzy", "0.2.3", "keyed"),
        ("jazzy", "0.2.0", "keyed"),
        ("humble", None, "plain"),
        ("humble", "0.1.2", "plain"),
        ("humble", "0.1.1", "keyed"),
        ("kilted", "0.6.2", "plain"),
        ("rolling", "0.5.0", "keyed"),
        ("rolling", "0.6.0", "plain"),
    ],
)
def test_rmw_target_per_distro_and_version(distro: str, version: str | None, attachment: str) -> None:
    target = ros2.rmw_target(distro, version)
    assert (target.distro, target.attachment) == (distro, attachment)
    assert distro in target.describe() and attachment in target.describe()


@pytest.mark.parametrize(
    ("distro", "version", "message"),
    [
        ("iron", None, "not supported: rmw_zenoh is released for humble, jazzy, kilted, rolling"),
        ("jazzy", "0.1.9", "predates the first jazzy release of rmw_zenoh_cpp (0.2.0)"),
        ("humble", "0.0.1", "predates the first humble release"),
        ("jazzy", "0.2", "is not MAJOR.MINOR.PATCH"),
        ("jazzy", "v0.2.3", "is not MAJOR.MINOR.PATCH"),
    ],
)
def test_unsupported_distros_are_refused_in_one_line(distro: str, version: str | None, message: str) -> None:
    with pytest.raises(ValueError) as err:
        ros2.rmw_target(distro, version)
    assert message in str(err.value) and "\n" not in str(err.value)


# -------------------------------------------------------------------------------------- liveliness tokens


def rmw_zenoh_parse(key: str) -> dict:
    """What rmw_zenoh's Entity::make(keyexpr) and keyexpr_to_qos take from a token (their checks, in Python)."""
    parts = key.split("/")
    assert parts[0] == "@ros2_lv" and all(parts), key
    entity = parts[5]
    assert entity in ("NN", "MP", "MS", "SS", "SC")
    out = {"domain": int(parts[1]), "zid": parts[2], "nid": parts[3], "id": parts[4], "entity": entity}
    out["node"] = parts[8].replace("%", "/")
    if entity == "NN":
        assert len(parts) == 9
        return out
    assert len(parts) == 13, key
    qos = parts[12].split(":")
    assert len(qos) == 6, qos
    history, deadline, lifespan, liveliness = (q.split(",") for q in qos[2:])
    assert len(history) == 2 and len(deadline) == 2 and len(lifespan) == 2 and len(liveliness) == 3
    out.update(
        topic=parts[9].replace("%", "/"),
        type=parts[10],
        hash=parts[11],
        reliability=int(qos[0] or 1),  # rmw_zenoh's defaults: reliable, volatile, keep-last, depth 42
        durability=int(qos[1] or 2),
        history=int(history[0] or 1),
        depth=int(history[1] or 42),
    )
    return out


def test_subscription_token_is_rmw_zenohs_ms_layout() -> None:
    key = ros2.subscription_liveliness_key(ZID, "fsd_w", "/lidar/top", node_id=5, entity_id=6, domain=3)
    assert key == (
        f"@ros2_lv/3/{ZID}/5/6/MS/%/%/fsd_w/%lidar%top/sensor_msgs::msg::dds_::PointCloud2_/"
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5/2:2:,5:,:,:,,"
    )
    got = rmw_zenoh_parse(key)
    assert (got["entity"], got["topic"], got["node"], got["nid"], got["id"]) == (
        "MS",
        "/lidar/top",
        "fsd_w",
        "5",
        "6",
    )
    # SensorDataQoS: best-effort (2) matches best-effort and reliable publishers; volatile (2); keep-last 5
    assert (got["reliability"], got["durability"], got["history"], got["depth"]) == (2, 2, 1, 5)
    pub = rmw_zenoh_parse(ros2.publisher_liveliness_key(ZID, "fsd_w", "/fsd/detections", node_id=5))
    assert (pub["entity"], pub["reliability"], pub["durability"], pub["depth"]) == ("MP", 1, 2, 1)


def test_humble_tokens_and_keys_have_no_type_hash() -> None:
    for key in (
        ros2.subscription_liveliness_key(ZID, "n", "/lidar/top", distro="humble"),
        ros2.publisher_liveliness_key(ZID, "n", "/o", ros2.DETECTED_OBJECTS, distro="humble"),
    ):
        assert rmw_zenoh_parse(key)["hash"] == "TypeHashNotSupported"
    assert ros2.publication_key("/o", ros2.DETECTED_OBJECTS, distro="humble") == (
        "0/o/autoware_perception_msgs::msg::dds_::DetectedObjects_/TypeHashNotSupported"
    )


# ------------------------------------------------------------------------------------- DetectedObjects


CLASSES = ("car", "truck", "bus", "pedestrian", "cyclist")


def test_detected_objects_round_trip_through_cdr() -> None:
    boxes = np.array(
        [
            [10.0, -2.0, 0.9, 4.2, 1.8, 1.6, 0.3],
            [-5.5, 7.0, 1.1, 0.8, 0.7, 1.7, -2.9],
            [1, 2, 3, 12, 2.5, 3.5, 3.1],
            [0, 0, 1, 1.8, 0.6, 1.7, 1.0],
        ],
        dtype=np.float32,
    )
    scores = np.array([0.9, 0.4, 0.05, 0.6], dtype=np.float32)
    labels = np.array([0, 3, 1, 4])
    payload = ros2.encode_detected_objects(
        boxes, scores, labels, CLASSES, "base_link", STAMP_NS, ros2.ORIENTATION_AVAILABLE
    )
    store = ros2.typestore()
    msg = store.deserialize_cdr(payload, ros2.DETECTED_OBJECTS)
    assert bytes(store.serialize_cdr(msg, ros2.DETECTED_OBJECTS)) == payload  # same bytes again
    assert msg.header.frame_id == "base_link"
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == STAMP_NS
    assert len(msg.objects) == 4
    cls_t = store.types["autoware_perception_msgs/msg/ObjectClassification"]
    # Autoware's label constants, from the registered definition: CAR=1 TRUCK=2 BUS=3 ... PEDESTRIAN=7
    assert (cls_t.UNKNOWN, cls_t.CAR, cls_t.TRUCK, cls_t.BUS, cls_t.TRAILER) == (0, 1, 2, 3, 4)
    assert (cls_t.MOTORCYCLE, cls_t.BICYCLE, cls_t.PEDESTRIAN) == (5, 6, 7)
    expected_labels = [cls_t.CAR, cls_t.PEDESTRIAN, cls_t.TRUCK, cls_t.BICYCLE]
    for obj, box, score, label in zip(msg.objects, boxes, scores, expected_labels, strict=True):
        assert math.isclose(obj.existence_probability, score, rel_tol=1e-6)
        assert len(obj.classification) == 1 and obj.classification[0].label == label
        assert math.isclose(obj.classification[0].probability, score, rel_tol=1e-6)
        kin = obj.kinematics
        pose = kin.pose_with_covariance.pose
        assert kin.orientation_availability == 2 and not kin.has_position_covariance
        assert not kin.has_twist and not kin.has_twist_covariance
        assert not kin.pose_with_covariance.covariance.any()
        q = pose.orientation
        yaw = ros2.yaw_from_quaternion(q.x, q.y, q.z, q.w)
        np.testing.assert_allclose(
            [pose.position.x, pose.position.y, pose.position.z], box[:3], rtol=0, atol=1e-6
        )
        assert abs(np.angle(np.exp(1j * (yaw - box[6])))) < 1e-6
        assert obj.shape.type == 0 and obj.shape.footprint.points == []  # BOUNDING_BOX
        d = obj.shape.dimensions
        np.testing.assert_allclose([d.x, d.y, d.z], box[3:6], rtol=0, atol=1e-6)
    default = store.deserialize_cdr(
        ros2.encode_detected_objects(boxes[:1], scores[:1], labels[:1], CLASSES, "f", 0),
        ros2.DETECTED_OBJECTS,
    )
    assert default.objects[0].kinematics.orientation_availability == 1  # SIGN_UNKNOWN unless told
    empty = ros2.encode_detected_objects(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), CLASSES, "f", 0)
    assert store.deserialize_cdr(empty, ros2.DETECTED_OBJECTS).objects == []
    with pytest.raises(ValueError, match="differ"):
        ros2.encode_detected_objects(np.zeros((2, 7)), np.zeros(1), np.zeros(2, int), CLASSES, "f", 0)
    with pytest.raises(ValueError, match="int32"):
        ros2.encode_detected_objects(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), CLASSES, "f", 2**62)


@pytest.mark.parametrize(
    ("name", "label"),
    [("car", 1), ("Truck", 2), ("bus", 3), ("trailer", 4), ("motorcycle", 5), ("cyclist", 6)]
    + [("bicycle", 6), ("pedestrian", 7), ("barrier", 0), ("traffic_cone", 0)],
)
def test_autoware_labels(name: str, label: int) -> None:
    assert ros2.autoware_label(name) == label


# REP 2011 (RIHS01) written for this test: the type description of a message and every type it references,
# fields only (names and types; no constants, defaults or comments), as compact JSON, then SHA-256.

#: rosidl FieldType ids of the .msg primitive types ('char' is uint8 in .msg files, 'byte' is octet).
_TYPE_IDS = {
    "int8": 2,
    "uint8": 3,
    "char": 3,
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "bool": 15,
    "byte": 16,
    "string": 17,
    "wstring": 18,
}
_NESTED, _BOUNDED_STRING = 1, 21
_FIXED_ARRAY, _BOUNDED_SEQ, _UNBOUNDED_SEQ = 48, 96, 144

# The upstream field lines of the common messages these types use (ros2/common_interfaces, rcl_interfaces).
_COMMON = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "sensor_msgs/msg/PointField": "string name\nuint32 offset\nuint8 datatype\nuint32 count",
    "sensor_msgs/msg/PointCloud2": "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
    "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Point32": "float32 x\nfloat32 y\nfloat32 z",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/msg/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/msg/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/msg/Polygon": "Point32[] points",
}

# The upstream field lines of autoware_perception_msgs (autowarefoundation/autoware_msgs, 1.12.0), transcribed
# here so that an edit of the product's copy shows up as a failure.
_AUTOWARE_UPSTREAM = {
    "autoware_perception_msgs/msg/DetectedObjects": "std_msgs/Header header\nDetectedObject[] objects",
    "autoware_perception_msgs/msg/DetectedObject": "float32 existence_probability\n"
    "ObjectClassification[] classification\nDetectedObjectKinematics kinematics\nShape shape",
    "autoware_perception_msgs/msg/DetectedObjectKinematics": "geometry_msgs/PoseWithCovariance "
    "pose_with_covariance\nbool has_position_covariance\nuint8 orientation_availability\n"
    "geometry_msgs/TwistWithCovariance twist_with_covariance\nbool has_twist\nbool has_twist_covariance",
    "autoware_perception_msgs/msg/ObjectClassification": "uint8 label\nfloat32 probability",
    "autoware_perception_msgs/msg/Shape": "uint8 type\ngeometry_msgs/Polygon footprint\n"
    "geometry_msgs/Vector3 dimensions",
}


def _fields(text: str) -> list[tuple[str, str]]:
    """(type, name) of each field line of a .msg text: comments, blank lines and constants dropped."""
    out = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        typ, rest = line.split(None, 1)
        if "=" in rest:
            continue  # a constant, e.g. 'uint8 CAR=1' or 'uint8 CAR = 1' (a default has no '=')
        out.append((typ, rest.split()[0]))
    return out


def _field_type(typ: str, package: str) -> tuple[dict, str | None]:
    base, increment, capacity = typ, 0, 0
    m = re.match(r"^(.*)\[(<=)?(\d*)\]$", typ)
    if m:
        base = m.group(1)
        if m.group(3) == "":
            increment = _UNBOUNDED_SEQ
        elif m.group(2):
            increment, capacity = _BOUNDED_SEQ, int(m.group(3))
        else:
            increment, capacity = _FIXED_ARRAY, int(m.group(3))
    string_capacity, nested = 0, None
    if base.startswith("string<="):
        tid, string_capacity = _BOUNDED_STRING, int(base[len("string<=") :])
    elif base in _TYPE_IDS:
        tid = _TYPE_IDS[base]
    else:
        pkg, _, name = base.rpartition("/")
        nested = f"{pkg or package}/msg/{name}"
        tid = _NESTED
    kind = {"type_id": increment + tid, "capacity": capacity, "string_capacity": string_capacity}
    return {**kind, "nested_type_name": nested or ""}, nested


def rihs01(msgtype: str, definitions: dict[str, str]) -> str:
    """RIHS01_<sha256> of msgtype from the field lines of it and of every type it references."""

    def describe(name: str) -> tuple[dict, list[str]]:
        package = name.split("/")[0]
        fields, refs = [], []
        for typ, field_name in _fields(definitions[name]):
            ftype, nested = _field_type(typ, package)
            fields.append({"name": field_name, "type": ftype})
            if nested:
                refs.append(nested)
        return {"type_name": name, "fields": fields}, refs

    main, todo = describe(msgtype)
    seen: dict[str, dict] = {}
    while todo:
        name = todo.pop()
        if name not in seen:
            seen[name], more = describe(name)
            todo.extend(more)
    hashable = {"type_description": main, "referenced_type_descriptions": [seen[k] for k in sorted(seen)]}
    text = json.dumps(hashable, separators=(", ", ": "), ensure_ascii=True, sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def test_this_rihs01_reproduces_the_hashes_published_upstream() -> None:
    # the PointCloud2 hash in rmw_zenoh keys (Jazzy) and the Detection3DArray hash of vision_msgs 4.x
    assert rihs01("sensor_msgs/msg/PointCloud2", _COMMON) == (
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
    )
    assert rihs01(ros2.DETECTION3D_ARRAY, {**_COMMON, **ros2._VISION_MSGS}) == (
        "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
    )


def test_detected_objects_rihs01_is_recomputed_from_the_msg_text() -> None:
    # the product's definitions hold exactly the upstream fields (its constants and comments aside)
    assert set(ros2._AUTOWARE_MSGS) == set(_AUTOWARE_UPSTREAM)
    for name, text in _AUTOWARE_UPSTREAM.items():
        assert _fields(ros2._AUTOWARE_MSGS[name]) == _fields(text), name
    for name in _AUTOWARE_UPSTREAM:
        ours = rihs01(name, {**_COMMON, **_AUTOWARE_UPSTREAM})
        assert ours == ros2.type_hash(name), name  # rosbags' hash of the registered types, used in keys
    key = ros2.publication_key("/perception/object_recognition/detection/objects", ros2.DETECTED_OBJECTS)
    assert key == (
        "0/perception/object_recognition/detection/objects/"
        "autoware_perception_msgs::msg::dds_::DetectedObjects_/"
        "RIHS01_2facd6b15786cbd1f720cdd23d22e6d60d2e7e83b8dff8fd401330e24edb187b"
    )
    # a changed field type changes the hash (the check can fail)
    changed = {**_COMMON, **_AUTOWARE_UPSTREAM}
    changed["autoware_perception_msgs/msg/ObjectClassification"] = "uint8 label\nfloat64 probability"
    assert rihs01(ros2.DETECTED_OBJECTS, changed) != ros2.type_hash(ros2.DETECTED_OBJECTS)
