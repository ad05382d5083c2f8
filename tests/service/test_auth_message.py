"""A client that cannot open its session is told that authentication may be the cause (issue 26, point 10).

zenoh raises the same "Unable to connect" whether no router listens or the router refused the credentials.
Against a real router session with usrpwd authentication on loopback (a user:password dictionary, as
deploy/zenoh/router.json5 has): no credentials, a wrong password, and no router at all each get a message
that says what to check and how to pass credentials; the right password opens the session.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from service_helpers import free_port

from service import cli
from service.settings import StartupError, load_client_settings
from service.transport import open_session

HOW = (
    "--zenoh-config FILE",
    "FSD_ZENOH_CONFIG=FILE",
    "transport: { auth: { usrpwd: { user: ..., password: ... } } }",
)


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("FSD_") or name == "ZENOH_CONFIG":
            monkeypatch.delenv(name)


@pytest.fixture
def router(tmp_path: Path) -> Iterator[int]:
    """A zenoh router session on loopback that requires user alice, password right."""
    users = tmp_path / "users.txt"
    users.write_text("alice:right\n")
    port = free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    session = zenoh.open(cfg)
    try:
        yield port
    finally:
        session.close()


def _client_file(tmp_path: Path, password: str) -> Path:
    path = tmp_path / f"client-{password}.json5"
    path.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"user": "alice", "password": password}}}}))
    return path


def _refusal(**settings) -> str:
    with pytest.raises(StartupError) as info:
        open_session(load_client_settings(mode="client", **settings)).close()
    return str(info.value)


def test_no_credentials_against_a_router_that_requires_them(router: int) -> None:
    msg = _refusal(connect=[f"tcp/127.0.0.1:{router}"])
    assert f"a router answers at ['tcp/127.0.0.1:{router}']" in msg, msg
    assert "authentication may be the cause: no credentials are configured" in msg, msg
    assert all(h in msg for h in HOW), msg
    assert ".rs:" not in msg and "\n" not in msg  # no Rust source location; one line


def test_a_wrong_password_names_the_user_and_the_file(router: int, tmp_path: Path) -> None:
    wrong = _client_file(tmp_path, "wrong")
    msg = _refusal(connect=[f"tcp/127.0.0.1:{router}"], zenoh_config=wrong)
    assert "authentication may be the cause" in msg and "credentials of user 'alice'" in msg, msg
    assert str(wrong) in msg and "dictionary" in msg, msg
    right = _client_file(tmp_path, "right")  # the router and the file format are fine otherwise
    open_session(
        load_client_settings(mode="client", connect=[f"tcp/127.0.0.1:{router}"], zenoh_config=right)
    ).close()


def test_no_router_still_mentions_authentication_and_how_to_pass_credentials() -> None:
    port = free_port()
    msg = _refusal(connect=[f"tcp/127.0.0.1:{port}"])
    assert f"is a zenoh router running and reachable at ['tcp/127.0.0.1:{port}']?" in msg, msg
    assert "If one is, authentication may be the cause" in msg and all(h in msg for h in HOW), msg


def test_the_cli_prints_it_on_one_line_with_status_2(router: int, capsys: pytest.CaptureFixture) -> None:
    rc = cli.main(["health", "--mode", "client", "--connect", f"tcp/127.0.0.1:{router}", "--timeout", "1"])
    err = capsys.readouterr().err
    assert (
        rc == 2
        and err.startswith("fsd-service health: could not open the zenoh session")
        and err.count("\n") == 1
    )
    assert "authentication may be the cause" in err and "--zenoh-config FILE" in err, err
