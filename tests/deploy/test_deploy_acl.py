"""Security of the deployed bus: deploy/zenoh/router.json5 (usrpwd + ACL + size cap) enforced on loopback.

A Python router session is opened from the committed router.json5 and clients from the committed
client-<role>.json5 files (see deploy_harness). Every "nothing arrives" check is ordered: the denied put
is followed, on the same session and link, by an allowed sentinel put, and the monitor waits for the
sentinel; the router handles one link's messages in order, so when the sentinel is seen the denied put
has already been dropped.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from deploy_harness import (
    ROUTER_CONFIG,
    ROUTER_TLS_CONFIG,
    Recorder,
    client_config_path,
    client_overrides,
    config_json,
    free_port,
    opened,
    read_config,
    router_config,
)

BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture(scope="module")
def router_port() -> Iterator[int]:
    """A router from deploy/zenoh/router.json5 on a free loopback port, for this module."""
    port = free_port()
    with opened(router_config(ROUTER_CONFIG, port)):
        yield port


def client(role: str, port: int, **extra: object) -> zenoh.Config:
    """The committed client config of a role, pointed at the loopback router."""
    return read_config(client_config_path(role), {**client_overrides(port), **extra})


@pytest.fixture
def monitor(router_port: int) -> Iterator[Recorder]:
    """A monitor-role session recording everything it may read (lidar/** and fsd/**)."""
    rec = Recorder()
    with opened(client("monitor", router_port)) as session:
        subs = [session.declare_subscriber(key, rec) for key in ("lidar/**", "fsd/**")]
        yield rec
        for sub in subs:
            sub.undeclare()


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    """Whether a declared publisher sees a matching subscriber within timeout_s (declarations propagate)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.02)
    return False


def test_router_config_is_secure_by_default() -> None:
    cfg = read_config(ROUTER_CONFIG)
    acl = config_json(cfg, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert config_json(cfg, "transport/auth/usrpwd/dictionary_file")
    assert config_json(cfg, "transport/unicast/lowlatency") is False
    assert 4_000_000 <= config_json(cfg, "transport/link/rx/max_message_size") <= 64 * 1024 * 1024


def test_publisher_put_on_lidar_reaches_a_subscriber(router_port: int, monitor: Recorder) -> None:
    with opened(client("publisher", router_port)) as pub:
        publisher = pub.declare_publisher("lidar/front/points", congestion_control=BLOCK)
        assert wait_matching(publisher), "publisher never saw the monitor's subscriber (ACL egress rule)"
        publisher.put(b"cloud-1")
        assert monitor.wait_key("lidar/front/points"), monitor.keys()
    assert ("lidar/front/points", b"cloud-1") in monitor.samples


def test_worker_subscriber_receives_clouds_and_worker_put_on_fsd_is_delivered(
    router_port: int, monitor: Recorder
) -> None:
    clouds = Recorder()
    with opened(client("worker", router_port)) as wk, opened(client("publisher", router_port)) as pub:
        wk.declare_subscriber("lidar/*/points", clouds)
        publisher = pub.declare_publisher("lidar/rear/points", congestion_control=BLOCK)
        assert wait_matching(publisher)
        publisher.put(b"cloud-rear")
        assert clouds.wait_key("lidar/rear/points")
        wk.put("fsd/detections", b"boxes")
        assert monitor.wait_key("fsd/detections")


def test_unauthenticated_client_cannot_connect_or_put(router_port: int, monitor: Recorder) -> None:
    anonymous = read_config(client_config_path("publisher"), client_overrides(router_port, timeout_ms=1500))
    anonymous.insert_json5("transport/auth/usrpwd", '{"user": null, "password": null}')
    with pytest.raises(zenoh.ZError):
        zenoh.open(anonymous)
    # Even a client told to keep going without a link delivers nothing.
    anonymous.insert_json5("connect/exit_on_failure", "false")
    try:
        session = zenoh.open(anonymous)
    except zenoh.ZError:
        session = None
    if session is not None:
        session.put("lidar/front/points", b"anonymous", congestion_control=BLOCK)
        session.close()
    with opened(client("publisher", router_port)) as pub:
        pub.put("lidar/sentinel/points", b"sentinel", congestion_control=BLOCK)
        assert monitor.wait_key("lidar/sentinel/points")
    assert b"anonymous" not in [p for _, p in monitor.samples]


def test_wrong_password_is_rejected(router_port: int) -> None:
    cfg = client("publisher", router_port, **{"connect/timeout_ms": 1500})
    cfg.insert_json5("transport/auth/usrpwd/password", '"not-the-password"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg)


def test_publisher_put_on_fsd_is_denied(router_port: int, monitor: Recorder) -> None:
    with opened(client("publisher", router_port)) as pub:
        pub.put("fsd/detections", b"forged-detections", congestion_control=BLOCK)
        pub.put("fsd/health/forged", b"forged-health", congestion_control=BLOCK)
        pub.put("lidar/sentinel/points", b"after-forgery", congestion_control=BLOCK)
        assert monitor.wait_key("lidar/sentinel/points")
    assert not [k for k in monitor.keys() if k.startswith("fsd/")]


def test_worker_put_on_lidar_is_denied(router_port: int, monitor: Recorder) -> None:
    with opened(client("worker", router_port)) as wk:
        wk.put("lidar/front/points", b"forged-cloud", congestion_control=BLOCK)
        wk.put("fsd/sentinel", b"after-forgery", congestion_control=BLOCK)
        assert monitor.wait_key("fsd/sentinel")
    assert not [k for k in monitor.keys() if k.startswith("lidar/")]


def test_monitor_can_read_but_not_write(router_port: int) -> None:
    seen = Recorder()
    with opened(client("worker", router_port)) as wk, opened(client("monitor", router_port)) as mon:
        wk.declare_subscriber("fsd/**", seen)
        mon.put("fsd/detections", b"monitor-forgery", congestion_control=BLOCK)
        mon.put("lidar/front/points", b"monitor-forgery", congestion_control=BLOCK)
        # The worker writes a sentinel that it also receives locally; use a second worker session instead.
        with opened(client("worker", router_port)) as wk2:
            wk2.put("fsd/sentinel", b"ok", congestion_control=BLOCK)
            assert seen.wait_key("fsd/sentinel")
        # The monitor may write nowhere, so no sentinel can follow its puts on its own link: allow a grace.
        time.sleep(0.3)
        assert b"monitor-forgery" not in [p for _, p in seen.samples]


def test_health_query_and_liveliness_through_the_acl(router_port: int) -> None:
    with opened(client("worker", router_port)) as wk, opened(client("monitor", router_port)) as mon:
        token = wk.liveliness().declare_token("fsd/workers/w1")
        queryable = wk.declare_queryable("fsd/health/w1", lambda q: q.reply("fsd/health/w1", b"ready"))
        replies: list[bytes] = []
        deadline = time.monotonic() + 5.0
        while not replies and time.monotonic() < deadline:
            replies = [r.ok.payload.to_bytes() for r in mon.get("fsd/health/*", timeout=1.0) if r.ok]
        assert replies == [b"ready"]
        alive = [str(r.ok.key_expr) for r in mon.liveliness().get("fsd/workers/*", timeout=2.0) if r.ok]
        assert alive == ["fsd/workers/w1"]
        with opened(client("publisher", router_port)) as pub:
            assert [r for r in pub.get("fsd/health/*", timeout=0.5) if r.ok] == []
        queryable.undeclare()
        token.undeclare()


def test_payload_over_the_size_limit_is_dropped(router_port: int, monitor: Recorder) -> None:
    limit = config_json(read_config(ROUTER_CONFIG), "transport/link/rx/max_message_size")
    with opened(client("publisher", router_port)) as pub:
        pub.put("lidar/huge/points", b"\0" * (limit + 1024), congestion_control=BLOCK)
        pub.put("lidar/big/points", b"\1" * 3_200_000, congestion_control=BLOCK)
        assert monitor.wait_key("lidar/big/points", timeout_s=10.0)
    sizes = {k: len(p) for k, p in monitor.samples}
    assert sizes["lidar/big/points"] == 3_200_000
    assert "lidar/huge/points" not in sizes


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="the openssl CLI is needed to make test certificates"
)
def test_tls_mtls_example_config_works(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    script = Path(__file__).resolve().parents[2] / "deploy" / "tls" / "gen-certs.sh"
    subprocess.run(["sh", str(script), str(pki)], check=True, capture_output=True, timeout=60)
    port = free_port()
    router_cfg = router_config(
        ROUTER_TLS_CONFIG,
        port,
        protocol="tls",
        extra={
            "transport/link/tls/listen_certificate": str(pki / "router.pem"),
            "transport/link/tls/listen_private_key": str(pki / "router.key"),
            "transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
        },
    )

    def tls_client(role: str, cert_role: str | None = None, timeout_ms: int = 3000) -> zenoh.Config:
        cert_role = cert_role or role
        return read_config(
            client_config_path(role, tls=True),
            {
                **client_overrides(port, protocol="tls", timeout_ms=timeout_ms),
                "transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
                "transport/link/tls/connect_certificate": str(pki / f"{cert_role}.pem"),
                "transport/link/tls/connect_private_key": str(pki / f"{cert_role}.key"),
            },
        )

    rec = Recorder()
    with opened(router_cfg), opened(tls_client("monitor")) as mon:
        mon.declare_subscriber("lidar/**", rec)
        with opened(tls_client("publisher")) as pub:
            pub.put("lidar/front/points", b"over-mtls", congestion_control=BLOCK)
            pub.put("fsd/detections", b"denied-over-mtls", congestion_control=BLOCK)
            assert rec.wait_key("lidar/front/points")
        links = [str(link.dst) for link in mon.info.links()]
        assert links and all(dst.startswith("tls/") for dst in links), links
        # mTLS: a client that presents no certificate cannot open a link.
        no_cert = tls_client("publisher", timeout_ms=1500)
        no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
        with pytest.raises(zenoh.ZError):
            zenoh.open(no_cert)
        # Plain TCP to the TLS listener fails as well.
        with pytest.raises(zenoh.ZError):
            zenoh.open(read_config(client_config_path("publisher"), client_overrides(port, timeout_ms=1500)))


ROS_CLOUD_KEY = "0/lidar/top/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_test"
ROS_TOKEN_KEY = "@ros2_lv/0/robotzid/0/1/MP/%/%/lidar%top/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_test"


def _ros2_granted_acl() -> dict:
    """router.json5's ACL with the grant of docs/DEPLOY.md ("ROS 2 robots"): the ros2-* rules for a robot
    (here the publisher user) and for the workers."""
    acl = config_json(read_config(ROUTER_CONFIG), "access_control")
    ros2 = [r["id"] for r in acl["rules"] if r["id"].startswith("ros2-")]
    assert ros2 == ["ros2-write", "ros2-write-matching", "ros2-read", "ros2-read-delivery"]
    assert not any(set(ros2) & set(p["rules"]) for p in acl["policies"]), "ROS keys must be off by default"
    for policy in acl["policies"]:
        if policy["id"] == "worker-policy":
            policy["rules"] += ros2
    acl["policies"].append({"id": "robot-policy", "subjects": ["publishers"], "rules": ros2})
    return acl


@pytest.mark.parametrize("granted", [False, True], ids=["default-deny", "granted"])
def test_ros2_keys_are_denied_by_default_and_flow_once_granted(granted: bool) -> None:
    """rmw_zenoh data keys (<domain>/**) and graph tokens (@ros2_lv/<domain>/**) pass only with the grant."""
    port = free_port()
    extra = {"access_control": _ros2_granted_acl()} if granted else None
    data, tokens, sentinel = Recorder(), Recorder(), Recorder()
    with opened(router_config(ROUTER_CONFIG, port, extra=extra)):
        with opened(client("worker", port)) as wk, opened(client("publisher", port)) as robot:
            wk.declare_subscriber("0/lidar/top/**", data)
            wk.liveliness().declare_subscriber("@ros2_lv/0/**", tokens)
            wk.declare_subscriber("lidar/sentinel/points", sentinel)
            # The sentinel subscriber is the worker's last declaration: once the robot's sentinel publisher matches
            # it, the router has every earlier one too, so neither the token nor a put below can race a
            # subscriber (a put or token the router saw first is not replayed to a subscriber without history).
            beacon = robot.declare_publisher("lidar/sentinel/points", congestion_control=BLOCK)
            assert wait_matching(beacon)
            token = robot.liveliness().declare_token(ROS_TOKEN_KEY)
            publisher = robot.declare_publisher(ROS_CLOUD_KEY, congestion_control=BLOCK)
            assert wait_matching(publisher) is granted
            publisher.put(b"cdr-cloud")
            # The sentinel follows the token and the cloud on the robot's link, so whatever the router let through
            # has reached the worker when it arrives.
            beacon.put(b"sentinel")
            assert sentinel.wait_key("lidar/sentinel/points")
            if granted:
                assert data.wait_key(ROS_CLOUD_KEY) and tokens.wait_key(ROS_TOKEN_KEY), (
                    data.keys(),
                    tokens.keys(),
                )
            else:
                assert data.keys() == [] and tokens.keys() == []
            token.undeclare()
