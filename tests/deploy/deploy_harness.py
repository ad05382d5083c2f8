"""Loopback harness of the deployment: the committed router and client configs, started from Python.

The router is a Python zenoh session in router mode opened from ``deploy/zenoh/router*.json5`` itself;
only what cannot hold outside a container is overridden: the listen endpoint (a free 127.0.0.1 port), the
path of the usrpwd dictionary and of TLS files (container paths under /run/secrets), and scouting (off).
Clients are opened from ``deploy/zenoh/client-*.json5`` with the connect endpoint pointed at that port.
Everything is bounded: finite connect timeouts, waits with deadlines, loopback only.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
ROUTER_CONFIG = ZENOH_DIR / "router.json5"
ROUTER_TLS_CONFIG = ZENOH_DIR / "router-tls.json5"
DEV_USERS = DEPLOY / "secrets" / "dev" / "zenoh_users.txt"
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
ROLES = ("publisher", "worker", "monitor")
NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def read_config(path: Path, overrides: dict[str, Any] | None = None) -> zenoh.Config:
    """zenoh.Config from a committed JSON5 file, then each override inserted at its key path."""
    cfg = zenoh.Config.from_file(str(path))
    for key, value in (overrides or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def config_json(cfg: zenoh.Config, key: str) -> Any:
    """One subtree of a config as plain Python data."""
    return json.loads(cfg.get_json(key))


def dev_users() -> dict[str, str]:
    """The development usrpwd dictionary: user -> password."""
    lines = [ln.strip() for ln in DEV_USERS.read_text().splitlines() if ln.strip()]
    return dict(ln.split(":", 1) for ln in lines)


def router_config(
    path: Path, port: int, protocol: str = "tcp", extra: dict[str, Any] | None = None
) -> zenoh.Config:
    """A committed router config with only the loopback-specific keys replaced.

    The listen endpoint becomes ``<protocol>/127.0.0.1:<port>``, scouting is off, and the usrpwd dictionary
    path (a container path) is pointed at the development dictionary *only if the file sets one*, so a
    router file without authentication stays without it and the tests notice.
    """
    cfg = read_config(path, {"listen/endpoints": [f"{protocol}/127.0.0.1:{port}"], "scouting": NO_SCOUTING})
    if config_json(cfg, "transport/auth/usrpwd/dictionary_file") is not None:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(DEV_USERS)))
    for key, value in (extra or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def client_overrides(port: int, protocol: str = "tcp", timeout_ms: int = 3000) -> dict[str, Any]:
    """Point a committed client config at the loopback router, with a finite connect timeout."""
    return {
        "connect/endpoints": [f"{protocol}/127.0.0.1:{port}"],
        "connect/timeout_ms": timeout_ms,
        "scouting": NO_SCOUTING,
    }


def client_config_path(role: str, tls: bool = False) -> Path:
    """deploy/zenoh/client-<role>.json5 (or its TLS variant)."""
    return ZENOH_DIR / (f"client-tls-{role}.json5" if tls else f"client-{role}.json5")


@contextmanager
def opened(cfg: zenoh.Config) -> Iterator[zenoh.Session]:
    """An open session, closed on exit."""
    session = zenoh.open(cfg)
    try:
        yield session
    finally:
        session.close()


class Recorder:
    """Thread-safe record of (key, payload) samples from subscriber callbacks, with bounded waits."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def keys(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.samples]

    def wait_for(self, predicate: Callable[[list[tuple[str, bytes]]], bool], timeout_s: float) -> bool:
        """Whether predicate(samples) became true within timeout_s."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self.samples):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_key(self, key: str, timeout_s: float = 5.0) -> bool:
        """Whether a sample on key arrived within timeout_s."""
        return self.wait_for(lambda samples: any(k == key for k, _ in samples), timeout_s)


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def interpolate_defaults(value: str) -> str:
    """Compose variable interpolation with every variable unset: ``${X:-default}`` -> ``default``."""
    return _VAR.sub(lambda m: m.group(2) or "", value)


def compose_document() -> dict[str, Any]:
    """deploy/docker-compose.yml parsed with yaml (anchors resolved)."""
    import yaml

    return yaml.safe_load(COMPOSE_FILE.read_text())


def compose_environment(service: str) -> dict[str, str]:
    """The `environment:` of one compose service, with compose defaults interpolated."""
    env = compose_document()["services"][service].get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {str(k): interpolate_defaults(str(v)) for k, v in env.items()}


def compose_secret_files(service: str) -> dict[str, Path]:
    """In-container path (/run/secrets/<target>) -> host file, for one service's secrets."""
    doc = compose_document()
    top = doc.get("secrets") or {}
    out: dict[str, Path] = {}
    for item in doc["services"][service].get("secrets") or []:
        source, target = (item, item) if isinstance(item, str) else (item["source"], item.get("target"))
        target = target or source
        host = interpolate_defaults(top[source]["file"])
        out[f"/run/secrets/{target}"] = (DEPLOY / host).resolve()
    return out
