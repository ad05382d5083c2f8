"""The docker-compose topology as processes: router, worker, replay publisher and a monitor on loopback.

The router is a Python router session from deploy/zenoh/router.json5. The worker (`fsd-service run`) and
the publisher (`fsd-service publish`, the compose `replay` command) run as subprocesses with exactly the
`environment:` of their compose services; only what names the container world is rewritten: the router
address `router:7447` becomes the loopback port, and `/run/secrets/<target>` becomes the host file compose
would mount there. OMP_NUM_THREADS is lowered to 1 for this shared 2-core test machine. The monitor is an
in-process session with the monitor role's committed client config; `fsd-service health` is run with the
worker's environment, as the image's HEALTHCHECK does.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from deploy_harness import (
    ROUTER_CONFIG,
    Recorder,
    client_config_path,
    client_overrides,
    compose_document,
    compose_environment,
    compose_secret_files,
    free_port,
    interpolate_defaults,
    opened,
    read_config,
    router_config,
)

pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT_S = 90.0
DETECTIONS_TIMEOUT_S = 90.0


def _service_commands() -> set[str]:
    """Subcommands `fsd-service` offers, or an empty set when the CLI is missing."""
    try:
        from service.cli import build_parser
    except ImportError:
        return set()
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return set(sub.choices)


pytestmark = pytest.mark.skipif(
    not {"run", "publish", "health"} <= _service_commands(),
    reason="service.cli has no `run`/`publish`/`health` command yet",
)


def process_env(service: str, port: int) -> dict[str, str]:
    """The environment of a compose service, rewritten for loopback (see the module docstring)."""
    secrets = compose_secret_files(service)
    env = {k: os.environ[k] for k in ("PATH", "HOME", "LANG", "TMPDIR") if k in os.environ}
    for key, value in compose_environment(service).items():
        value = value.replace("router:7447", f"127.0.0.1:{port}")
        env[key] = str(secrets.get(value, value))
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = str(ROOT)
    return env


def compose_command(service: str) -> list[str]:
    """The compose `command:` of a service, interpolated with defaults, run through `python -m service.cli`."""
    command = [interpolate_defaults(str(c)) for c in compose_document()["services"][service]["command"]]
    return [sys.executable, "-m", "service.cli", *command]


@pytest.fixture
def router_port() -> Iterator[int]:
    port = free_port()
    with opened(router_config(ROUTER_CONFIG, port)):
        yield port


def test_secrets_in_compose_env_resolve_to_committed_files() -> None:
    env = compose_environment("fsd")
    secrets = compose_secret_files("fsd")
    assert env["FSD_ZENOH_CONFIG"] in secrets
    assert secrets[env["FSD_ZENOH_CONFIG"]] == client_config_path("worker").resolve()
    assert compose_secret_files("replay")[compose_environment("replay")["FSD_ZENOH_CONFIG"]] == (
        client_config_path("publisher").resolve()
    )


def test_compose_topology_as_processes_detections_flow(router_port: int, tmp_path: Path) -> None:
    from schemas.messages import DetectionsV1

    detections = Recorder()
    logs = {name: open(tmp_path / f"{name}.log", "w+") for name in ("worker", "replay")}  # noqa: SIM115
    procs: dict[str, subprocess.Popen] = {}
    monitor_cfg = read_config(client_config_path("monitor"), client_overrides(router_port))
    try:
        with opened(monitor_cfg) as monitor:
            monitor.declare_subscriber("fsd/detections", detections)
            procs["worker"] = subprocess.Popen(
                compose_command("fsd"),
                env=process_env("fsd", router_port),
                cwd=tmp_path,
                stdout=logs["worker"],
                stderr=subprocess.STDOUT,
                text=True,
            )
            # The compose healthcheck (`fsd-service health --this-host`) with the worker's environment, until
            # ready: the worker's default id <hostname>-<pid> is this host's, so its own check passes.
            health_env = process_env("fsd", router_port)
            check = compose_document()["services"]["fsd"]["healthcheck"]["test"]
            assert check[:3] == ["CMD", "fsd-service", "health"], check
            deadline = time.monotonic() + READY_TIMEOUT_S
            healthy = False
            while time.monotonic() < deadline and procs["worker"].poll() is None:
                res = subprocess.run(
                    [sys.executable, "-m", "service.cli", *check[2:], "--timeout", "2"],
                    env=health_env,
                    cwd=tmp_path,
                    capture_output=True,
                    text=True,
                    timeout=30,
                )
                if res.returncode == 0:
                    healthy = True
                    break
                time.sleep(0.5)
            assert healthy, f"worker never reported ready:\n{_tail(logs['worker'])}"

            procs["replay"] = subprocess.Popen(
                compose_command("replay"),
                env=process_env("replay", router_port),
                cwd=tmp_path,
                stdout=logs["replay"],
                stderr=subprocess.STDOUT,
                text=True,
            )
            ok = detections.wait_for(lambda s: len(s) >= 2, DETECTIONS_TIMEOUT_S)
            assert ok, f"no detections\nworker:\n{_tail(logs['worker'])}\nreplay:\n{_tail(logs['replay'])}"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in procs.values():
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
    messages = [DetectionsV1.model_validate_json(payload) for _, payload in detections.samples]
    sensor = interpolate_defaults("${DEPLOY_REPLAY_SENSOR:-front}")
    assert {m.sensor_id for m in messages} == {sensor}
    assert [m.seq for m in messages] == sorted(m.seq for m in messages)
    assert procs["worker"].returncode == 0, (
        f"worker did not drain cleanly on SIGTERM:\n{_tail(logs['worker'])}"
    )
    for log in logs.values():
        log.close()


def _tail(log, chars: int = 3000) -> str:
    log.flush()
    log.seek(0)
    return log.read()[-chars:]
