"""ROS 2 message layer (service/ros2.py): rmw_zenoh keys, PointCloud2 decode, Detection3DArray encode.

No ROS install is needed: rosbags writes the same CDR a ROS 2 publisher sends.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from service_helpers import KITTI_SCAN

from schemas.messages import SENSOR_ID_PATTERN
from service import ros2
from service.codec import CloudRejected, CodecLimits

STAMP_NS = 1_700_000_000_123_456_789
# PointField datatypes (sensor_msgs/msg/PointField constants)
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
NUMPY = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}


def pointcloud2(
    fields: list[tuple[str, int, int]],
    columns: dict[str, np.ndarray],
    point_step: int,
    *,
    big_endian: bool = False,
    height: int = 1,
    row_pad: int = 0,
    is_dense: bool = True,
    frame_id: str = "velodyne",
    stamp_ns: int = STAMP_NS,
) -> bytes:
    """CDR bytes of a PointCloud2 written with rosbags: fields (name, offset, datatype), one array per field."""
    store = ros2.typestore()
    types = store.types
    n = len(next(iter(columns.values())))
    width = n // height
    row_step = width * point_step + row_pad
    raw = np.zeros((height, row_step), dtype=np.uint8)
    cells = raw[:, : width * point_step].reshape(height, width, point_step)
    order = ">" if big_endian else "<"
    for name, offset, datatype in fields:
        dtype = np.dtype(order + NUMPY[datatype])
        values = np.asarray(columns[name]).astype(dtype).reshape(height, width)
        cells[:, :, offset : offset + dtype.itemsize] = values.view(np.uint8).reshape(
            height, width, dtype.itemsize
        )
    pf = types["sensor_msgs/msg/PointField"]
    msg = types[ros2.POINTCLOUD2](
        header=ros2._header(frame_id, stamp_ns),
        height=height,
        width=width,
        fields=[
            pf(name=name, offset=offset, datatype=datatype, count=1) for name, offset, datatype in fields
        ],
        is_bigendian=big_endian,
        point_step=point_step,
        row_step=row_step,
        data=raw.reshape(-1),
        is_dense=is_dense,
    )
    return bytes(store.serialize_cdr(msg, ros2.POINTCLOUD2))


def packed(points: np.ndarray, **kw) -> bytes:
    fields = [(c, 4 * i, FLOAT32) for i, c in enumerate(("x", "y", "z", "intensity"))]
    return pointcloud2(
        fields, {c: points[:, i] for i, c in enumerate(("x", "y", "z", "intensity"))}, 16, **kw
    )


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    """A small synthetic cloud [N, 4] float32 whose intensity is an integer 0..255 (exact in every dtype)."""
    rng = np.random.default_rng(7)
    xyz = rng.uniform(-40, 40, size=(600, 3)).astype(np.float32)
    intensity = rng.integers(0, 256, size=(600, 1)).astype(np.float32)
    return np.hstack([xyz, intensity])


# ------------------------------------------------------------------------------------------- PointCloud2


def test_real_kitti_scan_decodes_to_the_same_points() -> None:
    if not KITTI_SCAN.is_file():
        pytest.skip(f"real KITTI scan not found at {KITTI_SCAN}")
    points = np.fromfile(KITTI_SCAN, dtype="<f4").reshape(-1, 4)  # [N, 4]
    out = ros2.decode_pointcloud2(packed(points))
    assert out.points.dtype == np.float32 and out.points.shape == points.shape
    np.testing.assert_array_equal(out.points, points)
    assert out.frame_id == "velodyne" and out.stamp_ns == STAMP_NS and out.num_dropped == 0
    assert not out.points.flags.writeable, "the packed layout is viewed, not copied"


@pytest.mark.parametrize("intensity_type", [UINT8, UINT16, FLOAT32, FLOAT64])
@pytest.mark.parametrize("big_endian", [False, True])
def test_padded_layouts_decode_to_the_same_points(cloud, intensity_type, big_endian) -> None:
    """Ouster/Velodyne-like layouts: extra fields, point_step 48 > 16, intensity in any dtype, either order."""
    ring = np.arange(len(cloud)) % 64
    t = np.linspace(0, 0.1, len(cloud))
    fields = [
        ("t", 0, FLOAT64),
        ("x", 8, FLOAT32),
        ("y", 12, FLOAT32),
        ("z", 16, FLOAT32),
        ("ring", 20, UINT16),
        ("intensity", 24, intensity_type),
        ("reflectivity", 40, UINT16),
    ]
    columns = {"t": t, "x": cloud[:, 0], "y": cloud[:, 1], "z": cloud[:, 2], "ring": ring}
    columns |= {"intensity": cloud[:, 3], "reflectivity": ring}
    out = ros2.decode_pointcloud2(pointcloud2(fields, columns, 48, big_endian=big_endian))
    np.testing.assert_array_equal(out.points, cloud)
    assert out.points.flags.c_contiguous


def test_big_endian_packed_and_organised_cloud_with_row_padding(cloud) -> None:
    cols = {c: cloud[:, i] for i, c in enumerate(("x", "y", "z", "intensity"))}
    fields = [(c, 4 * i, FLOAT32) for i, c in enumerate(("x", "y", "z", "intensity"))]
    big = ros2.decode_pointcloud2(pointcloud2(fields, cols, 16, big_endian=True))
    np.testing.assert_array_equal(big.points, cloud)
    organised = ros2.decode_pointcloud2(pointcloud2(fields, cols, 20, height=6, row_pad=12))
    assert (organised.height, organised.width) == (6, 100)
    np.testing.assert_array_equal(organised.points, cloud)


def test_missing_intensity_is_zero_and_float64_xyz_is_accepted(cloud) -> None:
    fields = [("x", 0, FLOAT64), ("y", 8, FLOAT64), ("z", 16, FLOAT64)]
    out = ros2.decode_pointcloud2(pointcloud2(fields, {c: cloud[:, i] for i, c in enumerate("xyz")}, 24))
    np.testing.assert_array_equal(out.points[:, :3], cloud[:, :3])
    assert not out.points[:, 3].any()


def test_non_finite_points_are_dropped_when_not_dense(cloud) -> None:
    bad = cloud.copy()
    bad[[3, 10], 0] = np.nan
    bad[20, 2] = np.inf
    out = ros2.decode_pointcloud2(packed(bad, is_dense=False))
    keep = np.ones(len(cloud), bool)
    keep[[3, 10, 20]] = False
    np.testing.assert_array_equal(out.points, cloud[keep])
    assert out.num_dropped == 3
    with pytest.raises(CloudRejected) as err:  # a 'dense' cloud that lies follows the codec policy
        ros2.decode_pointcloud2(packed(bad, is_dense=True))
    assert err.value.code == "nonfinite"
    dropped = ros2.decode_pointcloud2(packed(bad, is_dense=True), CodecLimits(nonfinite="drop"))
    assert dropped.num_dropped == 3


def test_empty_cloud(cloud) -> None:
    out = ros2.decode_pointcloud2(packed(cloud[:0]))
    assert out.points.shape == (0, 4) and out.points.dtype == np.float32


def _rejected(payload: bytes, **kw) -> CloudRejected:
    with pytest.raises(CloudRejected) as err:
        ros2.decode_pointcloud2(payload, **kw)
    assert isinstance(err.value, ValueError)
    return err.value


def test_malformed_cdr_raises_value_error(cloud) -> None:
    good = packed(cloud)
    for payload in (
        b"",
        b"\x00\x01",
        good[:100],
        good[:-17],
        b"\x00\x01\x00\x00" + b"\xff" * 64,
        b"\x07" * 80,
    ):
        err = _rejected(payload)
        assert err.code == "decode" and "PointCloud2" in str(err)
    text = bytes(
        ros2.typestore().serialize_cdr(
            ros2.typestore().types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"
        )
    )
    assert _rejected(text).code == "decode"


def _mutated(payload: bytes, **changes) -> bytes:
    """The PointCloud2 of payload with some top-level fields replaced, serialised again with rosbags."""
    store = ros2.typestore()
    msg = store.deserialize_cdr(payload, ros2.POINTCLOUD2)
    fields = {name: getattr(msg, name) for name in msg.__dataclass_fields__}
    return bytes(store.serialize_cdr(store.types[ros2.POINTCLOUD2](**(fields | changes)), ros2.POINTCLOUD2))


def test_inconsistent_layouts_name_the_field(cloud) -> None:
    cols = {c: cloud[:, i] for i, c in enumerate(("x", "y", "z", "intensity"))}
    err = _rejected(pointcloud2([("x", 0, FLOAT32), ("y", 4, FLOAT32)], cols, 16))
    assert (err.code, err.field) == ("schema", "fields") and "'z'" in str(err)
    err = _rejected(pointcloud2([("x", 0, INT16), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], cols, 16))
    assert (err.code, err.field) == ("dtype", "fields.x.datatype")
    err = _rejected(packed(cloud), limits=CodecLimits(max_points=100))
    assert (err.code, err.field) == ("limit", "width")

    good = packed(cloud)
    pf = ros2.typestore().types["sensor_msgs/msg/PointField"]
    packed_fields = [pf(name=c, offset=4 * i, datatype=FLOAT32, count=1) for i, c in enumerate("xyz")]
    z_past_the_point = [
        pf(name=c, offset=o, datatype=FLOAT32, count=1) for c, o in zip("xyz", (0, 4, 14), strict=True)
    ]
    cases = [
        ({"fields": z_past_the_point}, "fields.z.offset"),
        (
            {"fields": [pf(name="x", offset=0, datatype=FLOAT32, count=0), *packed_fields[1:3]]},
            "fields.x.count",
        ),
        ({"row_step": 16 * len(cloud) + 4}, "data"),
        ({"row_step": 8}, "row_step"),
        ({"width": len(cloud) + 1, "row_step": 16 * (len(cloud) + 1)}, "data"),
    ]
    for changes, field in cases:
        err = _rejected(_mutated(good, **changes))
        assert (err.code, err.field) == ("schema", field), (changes, err)
    dup = [pf(name=c, offset=4 * i, datatype=FLOAT32, count=1) for i, c in enumerate("xyzx")]
    assert _rejected(_mutated(good, fields=dup)).field == "fields"


def test_decoded_cloud_is_what_the_worker_takes(cloud) -> None:
    out = ros2.decode_pointcloud2(packed(cloud))
    decoded = ros2.decoded_cloud(out, ros2.sensor_id_from_topic("/lidar/top"), seq=5)
    assert decoded.msg.sensor_id == "lidar.top" and decoded.msg.frame_id == "velodyne"
    assert decoded.msg.stamp_ns == STAMP_NS and decoded.msg.seq == 5 and decoded.msg.num_points == len(cloud)
    np.testing.assert_array_equal(decoded.points, cloud)
    with pytest.raises(CloudRejected) as err:
        ros2.decoded_cloud(ros2.decode_pointcloud2(packed(cloud, frame_id="")), "lidar.top", 0)
    assert err.value.field == "header.frame_id"


# --------------------------------------------------------------------------------------- Detection3DArray


def test_detection3d_array_round_trips_through_rosbags() -> None:
    boxes = np.array(
        [
            [10.0, -2.0, 0.9, 4.2, 1.8, 1.6, 0.3],
            [-5.5, 7.0, 1.1, 0.8, 0.7, 1.7, -2.9],
            [1, 2, 3, 4, 5, 6, 3.1],
        ],
        dtype=np.float32,
    )
    scores = np.array([0.9, 0.4, 0.05], dtype=np.float32)
    labels = np.array([0, 1, 2])
    names = ("car", "pedestrian", "cyclist")
    payload = ros2.encode_detection3d_array(boxes, scores, labels, names, "velodyne", STAMP_NS)

    msg = ros2.typestore().deserialize_cdr(payload, ros2.DETECTION3D_ARRAY)
    assert msg.header.frame_id == "velodyne"
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == STAMP_NS
    assert len(msg.detections) == 3
    got = []
    for det in msg.detections:
        c, size = det.bbox.center, det.bbox.size
        q = c.orientation
        got.append(
            [
                c.position.x,
                c.position.y,
                c.position.z,
                size.x,
                size.y,
                size.z,
                ros2.yaw_from_quaternion(q.x, q.y, q.z, q.w),
            ]
        )
        assert det.header.frame_id == "velodyne" and len(det.results) == 1
        assert det.results[0].pose.pose == c and not det.results[0].pose.covariance.any()
        assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, rel_tol=1e-12)
    np.testing.assert_allclose(np.array(got), boxes, rtol=0, atol=1e-6)
    assert [d.results[0].hypothesis.class_id for d in msg.detections] == list(names)
    np.testing.assert_allclose([d.results[0].hypothesis.score for d in msg.detections], scores, atol=1e-7)

    empty = ros2.encode_detection3d_array(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), names, "f", 0)
    assert ros2.typestore().deserialize_cdr(empty, ros2.DETECTION3D_ARRAY).detections == []


def test_detection3d_array_refuses_mismatched_lengths_and_big_stamps() -> None:
    with pytest.raises(ValueError, match="differ"):
        ros2.encode_detection3d_array(np.zeros((2, 7)), np.zeros(1), np.zeros(2, int), ("car",), "f", 0)
    with pytest.raises(ValueError, match="int32"):
        ros2.encode_detection3d_array(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), ("car",), "f", 2**62)


# ------------------------------------------------------------------------------------------ keys and names


def test_keys_follow_the_rmw_zenoh_layout() -> None:
    assert ros2.subscription_key("/lidar/top") == "0/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/*"
    assert ros2.subscription_key("lidar/top/", domain=42).startswith("42/lidar/top/")
    # the PointCloud2 hash of the example; the Detection3DArray hash matches an independent
    # implementation's constant (rosbags computes both from the definitions)
    assert ros2.publication_key("/lidar/top", ros2.POINTCLOUD2) == (
        "0/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/"
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
    )
    assert ros2.publication_key("/fsd/detections") == (
        "0/fsd/detections/vision_msgs::msg::dds_::Detection3DArray_/"
        "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
    )
    assert ros2.publication_key("/fsd/detections", distro="humble").endswith("/TypeHashNotSupported")
    key = ros2.parse_key(ros2.publication_key("/a/b_c/d", ros2.POINTCLOUD2, domain=3))
    assert (key.domain, key.topic, key.msgtype) == (3, "/a/b_c/d", ros2.POINTCLOUD2)
    assert key.type_hash.startswith("RIHS01_")
    for bad_key in ("lidar/top/points", "x/a/sensor_msgs::msg::dds_::PointCloud2_/h", "0/a/PointCloud2/h"):
        with pytest.raises(ValueError):
            ros2.parse_key(bad_key)
    with pytest.raises(ValueError, match="domain"):
        ros2.subscription_key("/lidar", domain=300)


@pytest.mark.parametrize(
    ("topic", "sensor_id"),
    [
        ("/lidar/top", "lidar.top"),
        ("/velodyne_points", "velodyne_points"),
        ("robot1/lidar/front/", "robot1.lidar.front"),
    ],
)
def test_sensor_id_rule(topic: str, sensor_id: str) -> None:
    assert ros2.sensor_id_from_topic(topic) == sensor_id
    assert re.match(SENSOR_ID_PATTERN, sensor_id)


@pytest.mark.parametrize("topic", ["", "/", "/lidar//top", "/lidar/2d", "/lidar top", "/lidar/*", "/a.b"])
def test_invalid_topics_are_refused(topic: str) -> None:
    with pytest.raises(ValueError, match="topic"):
        ros2.sensor_id_from_topic(topic)


def test_attachment_is_rmw_zenohs_zenoh_ext_layout() -> None:
    zenoh_ext = pytest.importorskip("zenoh.ext")
    gid = ros2.entity_gid(ros2.publisher_liveliness_key("abc", "fsd", "/fsd/detections"))
    assert len(gid) == 16
    data = ros2.encode_attachment(7, STAMP_NS, gid)
    reference = zenoh_ext.z_serialize((zenoh_ext.Int64(7), zenoh_ext.Int64(STAMP_NS), gid)).to_bytes()
    assert data == reference
    assert ros2.decode_attachment(data) == ros2.RmwAttachment(7, STAMP_NS, gid)
    assert ros2.decode_attachment(None) is None and ros2.decode_attachment(b"\x01\x02") is None
    with pytest.raises(ValueError, match="16"):
        ros2.encode_attachment(1, 0, b"short")


def test_liveliness_keys_match_rmw_zenohs_graph_tokens() -> None:
    zid = "abcdef0123456789abcdef0123456789"
    # the token of rmw_zenoh's talker example (node 0, publisher entity 10, keep-last depth 7)
    assert ros2.publisher_liveliness_key(
        zid, "talker", "/chatter", "std_msgs/msg/String", node_id=0, entity_id=10, depth=7
    ) == (
        "@ros2_lv/0/abcdef0123456789abcdef0123456789/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
    )
    assert ros2.node_liveliness_key(zid, "fsd") == f"@ros2_lv/0/{zid}/0/0/NN/%/%/fsd"
    assert (
        "/%fsd%detections/vision_msgs::msg::dds_::Detection3DArray_/RIHS01_793f"
        in ros2.publisher_liveliness_key(zid, "fsd", "/fsd/detections")
    )
