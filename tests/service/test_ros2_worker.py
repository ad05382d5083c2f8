"""ROS 2 in and out of a worker process over real zenoh on loopback (no ROS install: rosbags writes the CDR).

A PointCloud2 of a real KITTI scan on rmw_zenoh's key gives DetectionsV1 with the ROS header echoed and a
vision_msgs Detection3DArray with the same boxes; a ROS sensor without settings gets its mount estimated;
malformed CDR gives ErrorV1 with exact counters; the worker declares rmw_zenoh's graph tokens (a node, a
subscription per input, a publisher per output); each output's attachment carries the GID rmw_zenoh derives
from that publisher's token (XXH3-128, recomputed here) and its own sequence; an Autoware DetectedObjects
goes out with the same boxes; a restarted worker gets new GIDs; Humble with rmw_zenoh 0.1.1 gets keys
without type hashes and the keyed attachment.
"""

from __future__ import annotations

import json
import queue
import struct
import time

import numpy as np
import pytest
import zenoh
from service_helpers import KITTI_SCAN

from schemas import DetectionsV1, ErrorV1
from service import ros2
from service.tools import query_health

STAMP_NS = 1_700_000_000_123_456_789
FLOAT32 = 7
TOPIC, BAD_TOPIC, RAW_TOPIC = "/lidar/top", "/lidar/bad", "/lidar/raw"  # raw: no --sensors entry
AW_TOPIC = "/lidar/aw"  # simulated clouds (canonical frame) for the output checks
AUTOWARE_OUT = "/perception/object_recognition/detection/objects"
SENSORS = [
    {"sensor_id": "lidar.top", "z_offset": 1.73},
    {"sensor_id": "lidar.bad", "z_offset": 1.73},
    {"sensor_id": "lidar.aw", "z_offset": 0.0},
]


def pointcloud2(points: np.ndarray, frame_id: str = "velodyne", stamp_ns: int = STAMP_NS) -> bytes:
    """CDR of a packed little-endian float32 x, y, z, intensity PointCloud2 (points [N, 4]) written by rosbags."""
    store = ros2.typestore()
    types = store.types
    pts = np.ascontiguousarray(points, dtype="<f4")
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )
    pf = types["sensor_msgs/msg/PointField"]
    msg = types[ros2.POINTCLOUD2](
        header=header,
        height=1,
        width=len(pts),
        fields=[
            pf(name=c, offset=4 * i, datatype=FLOAT32, count=1)
            for i, c in enumerate("x y z intensity".split())
        ],
        is_bigendian=False,
        point_step=16,
        row_step=16 * len(pts),
        data=pts.view(np.uint8).reshape(-1),
        is_dense=True,
    )
    return bytes(store.serialize_cdr(msg, ros2.POINTCLOUD2))


class Queues:
    """One queue per subscribed key; callbacks only copy the sample's parts and enqueue."""

    def __init__(self, session: zenoh.Session, *keys: str):
        self.queues: dict[str, queue.Queue] = {k: queue.Queue() for k in keys}
        self._subs = [
            session.declare_subscriber(k, lambda s, k=k: self.queues[k].put(self._copy(s))) for k in keys
        ]

    @staticmethod
    def _copy(sample: zenoh.Sample) -> tuple[str, bytes, bytes | None]:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        return str(sample.key_expr), sample.payload.to_bytes(), attachment

    def next(self, key: str, timeout_s: float = 60.0) -> tuple[str, bytes, bytes | None]:
        return self.queues[key].get(timeout=timeout_s)  # bounded: queue.Empty fails the test


def ros_publisher(session: zenoh.Session, topic: str) -> zenoh.Publisher:
    """A publisher on the concrete rmw_zenoh key of topic (Jazzy hash), once the worker's subscriber matches."""
    key = ros2.publication_key(topic, ros2.POINTCLOUD2)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    assert pub.matching_status.matching, "the worker's ROS 2 subscriber never matched"
    return pub


def sensor_stats(
    session: zenoh.Session, worker_id: str, sensor_id: str, received: int, timeout_s: float = 30.0
):
    """The sensor's health counters once `received` messages are in and none is queued or in flight (bounded)."""
    deadline = time.monotonic() + timeout_s
    while True:
        (h,) = query_health(session, worker_id, 2.0)
        found = [s for s in h.sensors if s.sensor_id == sensor_id]
        done = (
            found and found[0].received >= received and found[0].queue_depth == 0 and found[0].in_flight == 0
        )
        if done or time.monotonic() > deadline:
            assert found, f"sensor {sensor_id} never appeared in health"
            return found[0]
        time.sleep(0.1)


@pytest.fixture(scope="module")
def worker(checkpoint, worker_starter, tmp_path_factory):
    w = worker_starter(
        checkpoint,
        tmp_path_factory.mktemp("ros"),
        *(
            "--ros2-topic",
            TOPIC,
            "--ros2-topic",
            BAD_TOPIC,
            "--ros2-topic",
            RAW_TOPIC,
            "--ros2-topic",
            AW_TOPIC,
        ),
        *("--ros2-domain", "0", "--ros2-distro", "jazzy", "--ros2-autoware-topic", AUTOWARE_OUT),
        *("--sensors", json.dumps(SENSORS), "--max-wait-ms", "0"),
        worker_id="ros-w",
    )
    yield w
    assert w.terminate() == 0


def test_kitti_pointcloud2_gives_detections_and_a_detection3d_array(worker, session_to) -> None:
    if not KITTI_SCAN.is_file():
        pytest.skip(f"real KITTI scan not found at {KITTI_SCAN}")
    points = np.fromfile(KITTI_SCAN, dtype="<f4").reshape(-1, 4)  # [N, 4] Velodyne frame
    session = session_to(worker.endpoint)
    out_key = ros2.publication_key("/fsd/detections")
    q = Queues(session, "fsd/detections", out_key)
    pub = ros_publisher(session, TOPIC)
    gid = ros2.entity_gid(ros2.publisher_liveliness_key("0", "test", TOPIC, ros2.POINTCLOUD2))
    pub.put(pointcloud2(points), attachment=ros2.encode_attachment(5, time.time_ns(), gid))

    det = DetectionsV1.model_validate_json(q.next("fsd/detections")[1])
    assert (det.sensor_id, det.frame_id, det.stamp_ns, det.seq) == ("lidar.top", "velodyne", STAMP_NS, 5)
    assert len(det.boxes) > 0
    key, payload, attachment = q.next(out_key)
    assert (
        key
        == out_key
        == (
            "0/fsd/detections/vision_msgs::msg::dds_::Detection3DArray_/"
            "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
        )
    )
    rmw = ros2.decode_attachment(attachment)  # rmw_zenoh subscribers drop samples without it
    assert rmw is not None and rmw.sequence_number >= 1 and len(rmw.gid) == ros2.GID_SIZE
    arr = ros2.typestore().deserialize_cdr(payload, ros2.DETECTION3D_ARRAY)
    assert arr.header.frame_id == "velodyne"
    assert arr.header.stamp.sec * 10**9 + arr.header.stamp.nanosec == STAMP_NS
    assert len(arr.detections) == len(det.boxes)
    for d, b in zip(arr.detections, det.boxes, strict=True):
        c, q_ = d.bbox.center, d.bbox.center.orientation
        got = [c.position.x, c.position.y, c.position.z, d.bbox.size.x, d.bbox.size.y, d.bbox.size.z]
        np.testing.assert_allclose(got, [b.x, b.y, b.z, b.l, b.w, b.h], atol=1e-9)
        assert abs(np.angle(np.exp(1j * (ros2.yaw_from_quaternion(q_.x, q_.y, q_.z, q_.w) - b.yaw)))) < 1e-9
        assert (d.results[0].hypothesis.class_id, d.results[0].hypothesis.score) == (b.label, b.score)

    s = sensor_stats(session, worker.worker_id, "lidar.top", 1)
    assert (s.received, s.processed, s.dropped, s.rejected) == (1, 1, 0, 0)
    assert s.key.startswith("0/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/")
    assert s.mount is not None and s.mount.source == "settings" and not s.unconfigured  # --sensors applies


def test_a_ros_sensor_without_settings_gets_its_mount_estimated(worker, session_to) -> None:
    if not KITTI_SCAN.is_file():
        pytest.skip(f"real KITTI scan not found at {KITTI_SCAN}")
    points = np.fromfile(KITTI_SCAN, dtype="<f4").reshape(-1, 4)  # [N, 4] raw Velodyne frame, 1.73 m up
    session = session_to(worker.endpoint)
    q = Queues(session, "fsd/detections")
    pub = ros_publisher(session, RAW_TOPIC)
    for _ in range(3):  # one at a time: the estimate needs 3 clouds, none may be dropped
        pub.put(pointcloud2(points))
        det = DetectionsV1.model_validate_json(q.next("fsd/detections")[1])
        assert (det.sensor_id, det.frame_id) == ("lidar.raw", "velodyne")
    s = sensor_stats(session, worker.worker_id, "lidar.raw", 3)
    m = s.mount
    assert s.processed == 3 and m is not None, s
    assert (m.source, m.status, m.applied, s.unconfigured) == ("estimated", "ok", True, False), m
    assert m.height_m is not None and abs(m.height_m - 1.73) < 0.1, m


def test_malformed_cdr_gives_error_and_exact_counters(worker, session_to, clouds) -> None:
    session = session_to(worker.endpoint)
    q = Queues(session, "fsd/detections", "fsd/errors")
    pub = ros_publisher(session, BAD_TOPIC)
    good = pointcloud2(clouds[0], frame_id="lidar_bad_link", stamp_ns=42)
    for payload in (b"\x00\x01\x00\x00not a point cloud", good[: len(good) // 2]):  # no attachment: seq 0, 1
        pub.put(payload)
        err = ErrorV1.model_validate_json(q.next("fsd/errors")[1])
        assert err.sensor_id == "lidar.bad" and err.code == "decode" and "PointCloud2" in err.reason
        assert err.key.startswith("0/lidar/bad/") and err.worker_id == worker.worker_id
    pub.put(good)  # still served after the bad ones; its seq is the third message's count
    det = DetectionsV1.model_validate_json(q.next("fsd/detections")[1])
    assert (det.sensor_id, det.frame_id, det.stamp_ns, det.seq) == ("lidar.bad", "lidar_bad_link", 42, 2)

    s = sensor_stats(session, worker.worker_id, "lidar.bad", 3)
    assert (s.received, s.processed, s.dropped, s.rejected, s.last_seq) == (3, 1, 0, 2, 2)


def graph_tokens(session: zenoh.Session, domain: int = 0) -> list[str]:
    """Every rmw_zenoh liveliness token of a domain on the bus (a bounded liveliness query)."""
    replies = session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2.0)
    return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)


def rmw_gid(liveliness_key: str) -> bytes:
    """rmw_zenoh's GID of a token, computed here: XXH3-128 of the key, low then high 64 bits, little-endian."""
    xxhash = pytest.importorskip("xxhash")
    high, low = struct.unpack(">QQ", xxhash.xxh3_128(liveliness_key.encode()).digest())
    return struct.pack("<QQ", low, high)


def test_graph_tokens_let_ros2_tools_see_inputs_and_outputs(worker, session_to) -> None:
    keys = graph_tokens(session_to(worker.endpoint))
    by_kind: dict[str, list[list[str]]] = {}
    for key in keys:
        parts = key.split("/")
        by_kind.setdefault(parts[5], []).append(parts)
    (node,) = by_kind["NN"]
    assert node[8] == "fsd_ros_w" and node[3] == node[4]
    zid, nid = node[2], node[3]
    subs = {p[9]: p for p in by_kind["MS"]}  # `ros2 topic info /lidar/top` counts these as subscribers
    assert set(subs) == {"%lidar%top", "%lidar%bad", "%lidar%raw", "%lidar%aw"}
    pubs = {p[9]: p for p in by_kind["MP"]}
    assert set(pubs) == {"%fsd%detections", "%perception%object_recognition%detection%objects"}
    for parts in [*subs.values(), *pubs.values()]:
        assert len(parts) == 13 and (parts[2], parts[3], parts[8]) == (zid, nid, "fsd_ros_w"), parts
    for parts in subs.values():
        assert parts[10:] == [
            "sensor_msgs::msg::dds_::PointCloud2_",
            ros2.type_hash(ros2.POINTCLOUD2),
            "2:2:,5:,:,:,,",  # best-effort, volatile, keep-last 5
        ]
    assert pubs["%fsd%detections"][10] == "vision_msgs::msg::dds_::Detection3DArray_"
    assert pubs["%perception%object_recognition%detection%objects"][10:12] == [
        "autoware_perception_msgs::msg::dds_::DetectedObjects_",
        ros2.type_hash(ros2.DETECTED_OBJECTS),
    ]
    entity_ids = [int(p[4]) for p in [*subs.values(), *pubs.values()]]
    assert len(set(entity_ids)) == 6 and int(nid) not in entity_ids


def test_outputs_carry_rmw_gids_sequences_and_autoware_objects(worker, session_to, clouds) -> None:
    session = session_to(worker.endpoint)
    tokens = [k for k in graph_tokens(session) if "/MP/" in k]
    (vision_token,) = [k for k in tokens if "/%fsd%detections/" in k]
    (autoware_token,) = [k for k in tokens if "/%perception%object_recognition%detection%objects/" in k]
    vision_key = ros2.publication_key("/fsd/detections")
    autoware_key = ros2.publication_key(AUTOWARE_OUT, ros2.DETECTED_OBJECTS)
    q = Queues(session, "fsd/detections", vision_key, autoware_key)
    pub = ros_publisher(session, AW_TOPIC)
    sequences: dict[str, list[int]] = {vision_key: [], autoware_key: []}
    for i in range(2):  # one at a time, so each output's sequence numbers are consecutive
        pub.put(pointcloud2(clouds[i], frame_id="base_link", stamp_ns=STAMP_NS + i))
        det = DetectionsV1.model_validate_json(q.next("fsd/detections")[1])
        assert (det.sensor_id, det.frame_id, det.stamp_ns) == ("lidar.aw", "base_link", STAMP_NS + i)
        for key, token in ((vision_key, vision_token), (autoware_key, autoware_token)):
            got_key, _, attachment = q.next(key)
            rmw = ros2.decode_attachment(attachment)
            assert got_key == key and rmw is not None and len(attachment) == 33  # Jazzy >= 0.2.4 layout
            assert rmw.gid == rmw_gid(token)  # what `ros2 topic info -v` shows for this publisher
            sequences[key].append(rmw.sequence_number)
    for seq in sequences.values():
        assert seq[0] >= 1 and seq[1] == seq[0] + 1
    assert rmw_gid(vision_token) != rmw_gid(autoware_token)

    pub.put(pointcloud2(clouds[2], frame_id="base_link", stamp_ns=STAMP_NS + 2))
    det = DetectionsV1.model_validate_json(q.next("fsd/detections")[1])
    _, payload, _ = q.next(autoware_key)
    objects = ros2.typestore().deserialize_cdr(payload, ros2.DETECTED_OBJECTS)
    assert objects.header.frame_id == "base_link"
    assert objects.header.stamp.sec * 10**9 + objects.header.stamp.nanosec == STAMP_NS + 2
    assert len(objects.objects) == len(det.boxes) > 0
    for obj, b in zip(objects.objects, det.boxes, strict=True):
        pose = obj.kinematics.pose_with_covariance.pose
        dims = obj.shape.dimensions
        got = [pose.position.x, pose.position.y, pose.position.z, dims.x, dims.y, dims.z]
        np.testing.assert_allclose(got, [b.x, b.y, b.z, b.l, b.w, b.h], atol=1e-9)
        assert obj.shape.type == 0 and obj.classification[0].label == ros2.autoware_label(b.label)
        assert abs(obj.existence_probability - b.score) < 1e-6
        assert abs(obj.classification[0].probability - b.score) < 1e-6
        assert obj.kinematics.orientation_availability in (1, 2)
    q.next(vision_key)


def test_a_restarted_worker_gets_new_gids_and_humble_gets_its_layout(
    checkpoint, worker_starter, tmp_path, session_to, clouds
) -> None:
    """Same worker id three times: new GIDs each start (no spurious MESSAGE_LOST); then Humble rmw_zenoh 0.1.1."""
    args = ("--ros2-topic", "/lidar/r", "--ros2-domain", "7", "--max-wait-ms", "0")
    gids = []
    for _ in range(2):
        w = worker_starter(checkpoint, tmp_path, *args, "--ros2-distro", "jazzy", worker_id="ros-r")
        try:
            (token,) = [k for k in graph_tokens(session_to(w.endpoint), 7) if "/MP/" in k]
            gids.append(rmw_gid(token))
        finally:
            assert w.terminate() == 0
    assert gids[0] != gids[1]

    w = worker_starter(
        checkpoint, tmp_path, *args, "--ros2-distro", "humble", "--ros2-rmw-zenoh", "0.1.1", worker_id="ros-r"
    )
    try:
        session = session_to(w.endpoint)
        tokens = graph_tokens(session, 7)
        endpoints = [k.split("/") for k in tokens if "/NN/" not in k]  # the MS and the MP token
        assert len(tokens) == 3 and [p[11] for p in endpoints] == ["TypeHashNotSupported"] * 2
        (token,) = [k for k in tokens if "/MP/" in k]
        out_key = ros2.publication_key("/fsd/detections", domain=7, distro="humble")
        assert out_key.endswith("/TypeHashNotSupported")
        q = Queues(session, out_key)
        key = ros2.publication_key("/lidar/r", ros2.POINTCLOUD2, domain=7, distro="humble")
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.put(pointcloud2(clouds[0]), attachment=ros2.encode_attachment(3, 0, rmw_gid("x"), "keyed"))
        _, payload, attachment = q.next(out_key)
        assert len(attachment) == 77 and attachment[1:16] == b"sequence_number"  # the keyed layout
        rmw = ros2.decode_attachment(attachment)
        assert rmw is not None and rmw.sequence_number == 1 and rmw.gid == rmw_gid(token)
        assert ros2.typestore().deserialize_cdr(payload, ros2.DETECTION3D_ARRAY).header.frame_id == "velodyne"
    finally:
        assert w.terminate() == 0
