"""The README's live-view topology as three processes (issue 27 point 1): clouds and boxes in one view.

As in the README's "Live view" block, started together and in that order: `fsd-service run` listening on
one endpoint, `fsd-service publish --source sim` and `fsd-service view` both connecting to it (the flags
added here only pick free ports, a small checkpoint and bounded runs). With the worker and the publisher as
zenoh peers, the view gets the clouds only if the worker routes them to it: the view is a zenoh client by
default, and the worker routes every peer's samples to its clients. A WebSocket client then receives a
PointCloud and a SceneUpdate. 127.0.0.1 only, multicast scouting off (the default), every wait bounded.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from service_helpers import CLOUD_POINTS, ROOT, clean_env, free_port

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("google.protobuf")

from foxglove_ws import decode, first_messages  # noqa: E402

#: The worker loads torch and the model and warms up before its first detections (2 shared cores here).
FIRST_BOXES_TIMEOUT_S = 180.0


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)


def test_readme_topology_shows_clouds_and_boxes(checkpoint: Path, tmp_path: Path) -> None:
    bus, port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{bus}"
    service = [sys.executable, "-m", "service.cli"]
    worker_cmd = service + ["run", "--listen", endpoint, "--checkpoint", str(checkpoint)]
    worker_cmd += ["--warmup-points", "2000", "--worker-id", "w"]
    publish_cmd = service + ["publish", "--source", "sim", "--rate", "5", "--connect", endpoint]
    publish_cmd += ["--count", "900", "--max-points", str(CLOUD_POINTS)]
    view_cmd = service + ["view", "--port", str(port), "--connect", endpoint, "--duration", "400"]
    env = clean_env()
    env["OMP_NUM_THREADS"] = "1"  # a shared 2-core machine
    logs = {name: tmp_path / f"{name}.log" for name in ("worker", "publish")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name, cmd in (("worker", worker_cmd), ("publish", publish_cmd)):
            with open(logs[name], "w") as log:
                procs[name] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        view = procs["view"] = subprocess.Popen(
            view_cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True
        )
        assert view.stderr is not None
        ready = ""
        while f"ws://127.0.0.1:{port}" not in ready:  # "waiting for ..." lines first, while the worker starts
            line = view.stderr.readline()
            assert line, f"the view exited with {view.wait(10)} before serving:\n{ready}"
            ready += line
        with websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10, max_size=None
        ) as ws:
            topics = {"/lidar/front/points", "/fsd/detections/front"}
            channels, got = first_messages(ws, topics, timeout_s=FIRST_BOXES_TIMEOUT_S)
        _stop(view, signal.SIGINT)
        _, err = view.communicate(timeout=20)
    finally:
        for proc in procs.values():
            _stop(proc)
    logs_text = {name: path.read_text() for name, path in logs.items()}
    assert view.returncode == 0, err
    assert "invalid 0" in err, err
    cloud = decode(channels["/lidar/front/points"], got["/lidar/front/points"])
    assert channels["/lidar/front/points"]["schemaName"] == "foxglove.PointCloud"
    assert [f.name for f in cloud.fields][:3] == ["x", "y", "z"] and cloud.point_stride == 4 * len(
        cloud.fields
    )
    assert 0 < len(cloud.data) // cloud.point_stride <= CLOUD_POINTS
    assert np.isfinite(np.frombuffer(cloud.data, dtype="<f4")).all()
    assert channels["/fsd/detections/front"]["schemaName"] == "foxglove.SceneUpdate"
    update = decode(channels["/fsd/detections/front"], got["/fsd/detections/front"])
    assert len(update.deletions) == 1, logs_text  # every SceneUpdate first clears the previous boxes
    for entity in update.entities:  # boxes in the cloud's own frame, so they overlay the points
        assert entity.frame_id == cloud.frame_id and entity.id.startswith("front/")
        assert len(entity.cubes) == 1
