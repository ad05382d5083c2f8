"""The live-view overlay (deploy/docker-compose.view.yml) with the compose stack, as processes (issue 27 point 1).

The router is a Python router session from deploy/zenoh/router.json5; the worker (`fsd`), the publisher
(`replay`) and the `view` run as subprocesses with exactly their compose `command:` and `environment:`,
rewritten only where they name the container world (the router address, `/run/secrets/<target>`, and the
view's published port and host, which become a free loopback port). A WebSocket client offering only
`foxglove.websocket.v1` then receives a PointCloud and a SceneUpdate. Every wait is bounded.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from deploy_harness import (
    COMPOSE_FILE,
    DEPLOY,
    ROOT,
    ROUTER_CONFIG,
    compose_document,
    free_port,
    interpolate_defaults,
    opened,
    router_config,
)

yaml = pytest.importorskip("yaml")
pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("google.protobuf")

sys.path.insert(0, str(ROOT / "tests" / "service"))
from foxglove_ws import decode, first_messages  # noqa: E402

OVERLAY = DEPLOY / "docker-compose.view.yml"
#: Model load and warm-up of the shipped cpu checkpoint on a shared 2-core machine, then the first boxes.
FIRST_BOXES_TIMEOUT_S = 240.0


def _service(name: str) -> dict[str, Any]:
    doc = yaml.safe_load(OVERLAY.read_text()) if name == "view" else compose_document()
    return doc["services"][name]


def _env(name: str, router_port: int) -> dict[str, str]:
    """A compose service's environment for loopback: router address and secrets rewritten to host paths."""
    top = compose_document()["secrets"]
    secrets = {
        f"/run/secrets/{item['target']}": (
            DEPLOY / interpolate_defaults(top[item["source"]]["file"])
        ).resolve()
        for item in _service(name)["secrets"]
    }
    env = {k: os.environ[k] for k in ("PATH", "HOME", "LANG", "TMPDIR") if k in os.environ}
    for key, value in (_service(name).get("environment") or {}).items():
        value = interpolate_defaults(str(value)).replace("router:7447", f"127.0.0.1:{router_port}")
        env[key] = str(secrets.get(value, value))
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(ROOT)
    return env


def _command(name: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "service.cli",
        *(interpolate_defaults(str(c)) for c in _service(name)["command"]),
    ]


def test_view_overlay_is_a_monitor_client_of_the_router_on_a_loopback_port() -> None:
    view = _service("view")
    assert view["image"] == compose_document()["services"]["fsd"]["image"] and view["pull_policy"] == "never"
    assert view["command"][:1] == ["view"] and "--port" in view["command"]
    assert view["environment"]["FSD_CLIENT_CONNECT"] == "tcp/router:7447"
    assert [s["source"] for s in view["secrets"]] == ["zenoh_monitor_config"]
    port = view["command"][view["command"].index("--port") + 1]
    assert [interpolate_defaults(p) for p in view["ports"]] == [f"127.0.0.1:8765:{port}"]


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose binary not installed")
def test_view_overlay_resolves_with_the_base_file() -> None:
    res = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE_FILE), "-f", str(OVERLAY), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin"},
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    services = yaml.safe_load(res.stdout)["services"]
    assert set(services) == {"router", "fsd", "replay", "monitor", "view"}
    assert services["view"]["secrets"][0]["target"] == "zenoh-client.json5"


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def test_compose_stack_with_the_view_overlay_shows_clouds_and_boxes(tmp_path: Path) -> None:
    router_port, ws_port = free_port(), free_port()
    view_cmd = _command("view")
    view_cmd[view_cmd.index("--port") + 1] = str(ws_port)
    view_cmd[view_cmd.index("--host") + 1] = "127.0.0.1"
    procs: dict[str, subprocess.Popen] = {}
    logs = {name: tmp_path / f"{name}.log" for name in ("fsd", "replay")}
    with opened(router_config(ROUTER_CONFIG, router_port)):
        try:
            for name in ("fsd", "replay"):
                with open(logs[name], "w") as log:
                    procs[name] = subprocess.Popen(
                        _command(name),
                        env=_env(name, router_port),
                        cwd=tmp_path,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                    )
            view = procs["view"] = subprocess.Popen(
                view_cmd, env=_env("view", router_port), cwd=tmp_path, stderr=subprocess.PIPE, text=True
            )
            assert view.stderr is not None
            ready = view.stderr.readline()  # the monitor config blocks in open until the router answers
            assert f"ws://127.0.0.1:{ws_port}" in ready, ready + (view.stderr.read() if view.poll() else "")
            with websockets_sync.connect(
                f"ws://127.0.0.1:{ws_port}",
                subprotocols=["foxglove.websocket.v1"],
                open_timeout=10,
                max_size=None,
            ) as ws:
                sensor = interpolate_defaults("${DEPLOY_REPLAY_SENSOR:-front}")
                topics = {f"/lidar/{sensor}/points", f"/fsd/detections/{sensor}"}
                try:
                    channels, got = first_messages(ws, topics, timeout_s=FIRST_BOXES_TIMEOUT_S)
                except AssertionError as exc:
                    tails = {n: p.read_text()[-2000:] for n, p in logs.items()}
                    raise AssertionError(f"{exc}\n{tails}") from None
            _stop(view, signal.SIGINT)
            _, err = view.communicate(timeout=20)
        finally:
            for proc in procs.values():
                _stop(proc)
    assert view.returncode == 0, err
    cloud = decode(channels[f"/lidar/{sensor}/points"], got[f"/lidar/{sensor}/points"])
    assert cloud.point_stride == 4 * len(cloud.fields) and len(cloud.data) > 0
    update = decode(channels[f"/fsd/detections/{sensor}"], got[f"/fsd/detections/{sensor}"])
    assert len(update.deletions) == 1
    assert all(e.frame_id == cloud.frame_id for e in update.entities)
