"""Service settings: defaults, FSD_ environment, CLI-style overrides, sensor transforms, clear startup errors."""

from __future__ import annotations

import json
import re
import socket
import time

import numpy as np
import pytest
import zenoh

from service.settings import SensorSettings, StartupError, load_client_settings, load_worker_settings
from service.transport import open_session, sensor_from_key, zenoh_config


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("FSD_") or name == "ZENOH_CONFIG":
            monkeypatch.delenv(name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_defaults_work_alone() -> None:
    s = load_worker_settings()
    assert (s.mode, s.listen, s.connect, s.multicast_scouting) == ("peer", ["tcp/127.0.0.1:7447"], [], False)
    assert (s.checkpoint, s.device, s.input_key) == ("cpu", "cpu", "lidar/*/points")
    cfg = zenoh_config(s)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    c = load_client_settings()
    assert (c.listen, c.connect) == ([], ["tcp/127.0.0.1:7447"])


def test_environment_then_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FSD_MAX_BATCH", "8")
    monkeypatch.setenv("FSD_LISTEN", "tcp/127.0.0.1:1000,tcp/127.0.0.1:1001")
    monkeypatch.setenv("FSD_SENSORS", '[{"sensor_id": "kitti", "z_offset": 1.73}]')
    s = load_worker_settings()
    assert s.max_batch == 8 and s.listen == ["tcp/127.0.0.1:1000", "tcp/127.0.0.1:1001"]
    assert s.sensors[0].z_offset == 1.73
    s = load_worker_settings(max_batch=2, listen=["tcp/127.0.0.1:2000"], device=None)  # None = flag not given
    assert s.max_batch == 2 and s.listen == ["tcp/127.0.0.1:2000"] and s.device == "cpu"


@pytest.mark.parametrize(
    "overrides, needle",
    [
        ({"max_batch": 0}, "max_batch"),
        ({"device": "tpu"}, "device"),
        ({"checkpoint": "/nonexistent/model.pt"}, "does not exist"),
        ({"worker_id": "a/b"}, "worker_id"),
        ({"zenoh_config": "/nonexistent/zenoh.json5"}, "does not exist"),
        ({"sensors": [{"z_offset": 1.0}]}, "exactly one of"),
        (
            {
                "sensors": [
                    {
                        "sensor_id": "a",
                        "canonical_from_sensor": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                    }
                ]
            },
            "orthonormal",
        ),
        ({"sensors": [{"sensor_id": "a", "canonical_from_sensor": [[1, 0, 0, 0]] * 4}]}, "last row"),
        ({"sensors": [{"key": "lidar/a*/points"}]}, "not a zenoh key expression"),
        ({"mode": "bogus"}, "mode"),
    ],
)
def test_bad_settings_raise_startup_errors_naming_the_field(overrides: dict, needle: str) -> None:
    with pytest.raises(StartupError, match=needle):
        load_worker_settings(**overrides)


def test_zenoh_config_file_is_the_base_and_explicit_settings_win(tmp_path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] }, /* comment */ }')
    cfg = zenoh_config(load_client_settings(zenoh_config=path))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    cfg = zenoh_config(load_client_settings(zenoh_config=path, connect=["tcp/127.0.0.1:10"]))
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:10"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_bad_zenoh_config_file_is_a_startup_error(tmp_path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "bogus" }')
    with pytest.raises(StartupError, match="bad zenoh configuration"):
        zenoh_config(load_client_settings(zenoh_config=path))


def test_unreachable_router_in_client_mode_is_a_clear_error() -> None:
    port = _free_port()
    settings = load_client_settings(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    t0 = time.monotonic()
    with pytest.raises(StartupError, match="router running and reachable"):
        open_session(settings)
    assert time.monotonic() - t0 < 30


def test_busy_listen_port_is_a_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(StartupError, match="already listening"):
            open_session(load_worker_settings(listen=[f"tcp/127.0.0.1:{port}"]))


def test_sensor_matching_by_id_then_key_pattern() -> None:
    s = load_worker_settings(
        sensors=[
            {"sensor_id": "front", "z_offset": 1.73},
            {"key": "lidar/nusc$*/points", "intensity_scale": 1 / 255},
        ]
    )
    assert s.sensor_for("front", "lidar/front/points").z_offset == 1.73
    assert s.sensor_for("nusc_top", "lidar/nusc_top/points").intensity_scale == pytest.approx(1 / 255)
    assert s.sensor_for("rear", "lidar/rear/points") is None


def test_sensor_transform_composes_extrinsic_then_z_offset() -> None:
    rot = [[0, -1, 0, 5], [1, 0, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]
    t = SensorSettings(sensor_id="a", canonical_from_sensor=rot, z_offset=1.0).transform()
    p = t @ np.array([1.0, 2.0, 3.0, 1.0])
    assert np.allclose(p[:3], [5 - 2, 1, 3 + 0.5 + 1.0])


def test_sensor_from_key() -> None:
    assert sensor_from_key("lidar/*/points", "lidar/front/points") == "front"
    assert sensor_from_key("car/*/lidar/*/points", "car/a/lidar/b/points") == "a/b"
    assert sensor_from_key("lidar/**", "lidar/x/y") == "lidar/x/y"
    assert sensor_from_key("lidar/hd$*/points", "lidar/hd_roof/points") == "hd_roof"
    assert zenoh.KeyExpr("lidar/*/points").intersects(zenoh.KeyExpr("lidar/front/points"))


@pytest.mark.parametrize("key", ["lidar/**", "car/*/lidar/*/points", "lidar/front/points", "lidar/front*/x"])
def test_input_key_must_name_the_sensor_in_one_wildcard_chunk(key: str) -> None:
    with pytest.raises(StartupError, match="input_key"):
        load_worker_settings(input_key=key)
    assert load_worker_settings(input_key="lidar/hd$*/points").input_key == "lidar/hd$*/points"


def test_zenoh_config_env_var_is_honoured(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "worker.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    s = load_worker_settings()
    assert s.zenoh_config == path
    assert json.loads(zenoh_config(s).get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_ros2_topics_and_domain_from_env_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    s = load_worker_settings()
    assert (s.ros2_topics, s.ros2_domain, s.ros2_output_topic) == ([], 0, "/fsd/detections")
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    monkeypatch.setenv("FSD_ROS2_TOPICS", "/lidar/top, /robot1/lidar/front/")
    s = load_worker_settings()
    assert s.ros2_domain == 7
    assert s.ros2_sensors() == {"/lidar/top": "lidar.top", "/robot1/lidar/front/": "robot1.lidar.front"}
    monkeypatch.setenv("FSD_ROS2_DOMAIN", "9")  # ours before ROS's variable, a flag before both
    assert load_worker_settings().ros2_domain == 9
    assert load_worker_settings(ros2_domain=3, ros2_topics=["/a"]).ros2_sensors() == {"/a": "a"}


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"ros2_topics": ["/lidar/top", "lidar/top/"]}, "same topic"),
        ({"ros2_topics": ["/lidar.top"]}, "ROS 2 name token"),
        ({"ros2_domain": 233}, "ros2_domain"),
        ({"ros2_output_topic": "/fsd/*"}, "ros2_output_topic"),
        ({"ros2_autoware_topic": "/objects/2d"}, "ros2_autoware_topic"),
        ({"ros2_topics": ["/a"], "ros2_autoware_topic": "fsd/detections"}, "give the two outputs"),
        ({"ros2_topics": ["/a"], "ros2_distro": "iron"}, "ROS 2 distro 'iron' is not supported"),
        ({"ros2_topics": ["/a"], "ros2_rmw_zenoh": "0.1.9"}, "predates the first jazzy release"),
        ({"ros2_topics": ["/a"], "ros2_rmw_zenoh": "latest"}, "is not MAJOR.MINOR.PATCH"),
    ],
)
def test_bad_ros2_settings_are_startup_errors(overrides: dict, needle: str) -> None:
    with pytest.raises(StartupError, match=re.escape(needle)):
        load_worker_settings(**overrides)


def test_ros2_distro_from_ros_distro_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DISTRO", raising=False)
    s = load_worker_settings(ros2_topics=["/a"])
    assert (s.ros2_distro, s.ros2_rmw_zenoh, s.ros2_autoware_topic) == ("jazzy", None, None)
    assert (s.ros2_target().distro, s.ros2_target().attachment) == ("jazzy", "plain")
    monkeypatch.setenv("ROS_DISTRO", "humble")  # a sourced ROS 2 environment says which distro
    s = load_worker_settings(ros2_topics=["/a"], ros2_rmw_zenoh="0.1.1")
    assert (s.ros2_target().distro, s.ros2_target().attachment) == ("humble", "keyed")
    assert load_worker_settings(ros2_topics=["/a"], ros2_distro="kilted").ros2_target().distro == "kilted"
    monkeypatch.setenv("ROS_DISTRO", "noetic")  # checked only for a worker with ROS 2 topics
    assert load_worker_settings().ros2_distro == "noetic"
    with pytest.raises(StartupError, match="noetic"):
        load_worker_settings(ros2_topics=["/a"])
