"""zenoh edge of the service: session config from settings, encodings and QoS of every stream.

QoS (reference/zenoh.md §5): clouds are published with BLOCK congestion control (DROP loses fragmented
multi-MB messages through a router); the worker's small outputs use BLOCK too (DROP's 1 ms patience lost
some on a starved CPU) with REAL_TIME priority and express so they overtake queued cloud fragments. ``transport/unicast/lowlatency`` is never enabled: it
cannot carry fragmented messages.
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Mapping
from typing import Any

import zenoh

from service.settings import StartupError, ZenohSettings

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding.APPLICATION_JSON


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh.Config these settings describe.

    Without a file: mode, listen and connect from the settings. With a file: the file is the base and only
    the settings given explicitly (env or CLI) override it. Multicast scouting is always set from
    ``multicast_scouting`` (off unless asked for); gossip follows it.
    """
    explicit = settings.model_fields_set
    try:
        if settings.zenoh_config is not None:
            cfg = zenoh.Config.from_file(str(settings.zenoh_config))
        else:
            cfg = zenoh.Config()
            explicit = explicit | {"mode", "listen", "connect", "lease_ms"}
        if "mode" in explicit:
            cfg.insert_json5("mode", json.dumps(settings.mode))
        if "listen" in explicit:
            cfg.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if "connect" in explicit:
            cfg.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if "lease_ms" in explicit and settings.lease_ms is not None:
            cfg.insert_json5("transport/link/tx/lease", json.dumps(settings.lease_ms))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        cfg.insert_json5("scouting/gossip/enabled", json.dumps(settings.multicast_scouting))
    except zenoh.ZError as exc:
        source = settings.zenoh_config or "settings"
        raise StartupError(f"bad zenoh configuration ({source}): {exc}") from None
    return cfg


def open_session(settings: ZenohSettings, extra: Mapping[str, Any] | None = None) -> zenoh.Session:
    """Open a zenoh session or raise StartupError naming the endpoints that failed and what to check.

    extra: zenoh config keys set on top of the settings' config (``{"connect/timeout_ms": 1000}``).
    """
    cfg = zenoh_config(settings)
    try:
        for key, value in (extra or {}).items():
            cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise StartupError(f"bad zenoh configuration (extra keys {dict(extra or {})}): {exc}") from None
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        mode = json.loads(cfg.get_json("mode")) or "peer"
        endpoints = json.loads(cfg.get_json("connect/endpoints"))
        listen = json.loads(cfg.get_json("listen/endpoints"))
        if mode == "client":
            hint = _client_hint(cfg, settings, endpoints)
        else:
            hint = f"is another process already listening on {listen}? (pick another with --listen)"
        said = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()  # zenoh's Rust source location
        raise StartupError(f"could not open the zenoh session in {mode} mode: {said}; {hint}") from None


#: How a client passes its credentials (README, Deploy): the usrpwd block of a zenoh config file.
CREDENTIALS_HOW = (
    "pass them in a zenoh JSON5 config file holding transport: { auth: { usrpwd: { user: ..., password: ... } } } "
    "with --zenoh-config FILE or FSD_ZENOH_CONFIG=FILE (e.g. deploy/zenoh/client-publisher.json5)"
)


def _client_hint(cfg: zenoh.Config, settings: ZenohSettings, endpoints: list[str]) -> str:
    """What to check when a client session does not open: the router, or its authentication.

    zenoh says the same ("Unable to connect") whether nothing listens or the router refused the
    credentials; a TCP connect to each endpoint tells the two apart where it can."""
    user = _config_value(cfg, "transport/auth/usrpwd/user")
    source = settings.zenoh_config or "the settings"
    if user:
        auth = (
            f"authentication may be the cause: check that the credentials of user {user!r} "
            f"(transport/auth/usrpwd in {source}) match the router's user:password dictionary"
        )
    else:
        auth = (
            "authentication may be the cause: no credentials are configured, and a router that requires "
            f"them (usrpwd, as deploy/zenoh/router.json5 does) refuses the session; {CREDENTIALS_HOW}"
        )
    answering = [ep for ep in endpoints if _tcp_answers(ep)]
    if answering:
        return f"a router answers at {answering} but did not accept this session: {auth}"
    return f"is a zenoh router running and reachable at {endpoints}? If one is, {auth}"


def _config_value(cfg: zenoh.Config, key: str):
    try:
        return json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError):  # the key is absent from this zenoh version's config
        return None


def _tcp_answers(endpoint: str, timeout_s: float = 0.5) -> bool:
    """Whether a TCP connection to a tcp/ or tls/ endpoint (``tcp/host:port``) is accepted."""
    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "tls", "ws"):
        return False
    host, _, port = addr.split("#")[0].split("?")[0].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def sensor_from_key(pattern: str, key: str) -> str:
    """Sensor id of a cloud key: the chunks that fill pattern's wildcard chunks (``*``, ``front$*``), else the key.

    ``sensor_from_key("lidar/*/points", "lidar/front/points") == "front"``;
    ``sensor_from_key("lidar/hd$*/points", "lidar/hd_roof/points") == "hd_roof"``. Several wildcard chunks
    are joined with '/' (the worker's settings refuse such input keys: a payload sensor_id has no '/').
    """
    pat, chunks = pattern.split("/"), key.split("/")
    if len(pat) == len(chunks) and "**" not in pat:
        picked = [c for p, c in zip(pat, chunks, strict=True) if "*" in p]
        if picked:
            return "/".join(picked)
    return key
