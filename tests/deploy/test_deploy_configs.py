"""Static checks of deploy/: zenoh configs parse and agree, compose validates, Dockerfile and docs match.

No Docker engine is needed: `docker-compose config` (Debian's docker-compose) only parses and resolves the
files; it is skipped only when the binary is absent.
"""

from __future__ import annotations

import fnmatch
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from deploy_harness import (
    COMPOSE_FILE,
    DEPLOY,
    ROLES,
    ROOT,
    ROUTER_CONFIG,
    ROUTER_TLS_CONFIG,
    ZENOH_DIR,
    client_config_path,
    compose_document,
    compose_environment,
    config_json,
    dev_users,
    read_config,
)

yaml = pytest.importorskip("yaml")

ALL_ZENOH_FILES = sorted(ZENOH_DIR.glob("*.json5"))
OVERLAYS = [[], ["docker-compose.tls.yml"], ["docker-compose.gpu.yml"]]


def settings_env_vars() -> dict[str, set[str]]:
    """Environment variable names the service settings read: {'worker': {...}, 'client': {...}}."""
    from pydantic import AliasChoices

    from service.settings import ClientSettings, WorkerSettings

    out: dict[str, set[str]] = {}
    for role, cls in (("worker", WorkerSettings), ("client", ClientSettings)):
        prefix = cls.model_config["env_prefix"]
        names: set[str] = set()
        for name, field in cls.model_fields.items():
            alias = field.validation_alias
            if isinstance(alias, AliasChoices):
                names.update(c for c in alias.choices if isinstance(c, str) and c.isupper())
            else:
                names.add(prefix + name.upper())
        out[role] = names
    return out


def test_every_zenoh_file_parses_with_zenoh() -> None:
    assert {p.name for p in ALL_ZENOH_FILES} >= {"router.json5", "router-tls.json5"} | {
        f"client-{r}.json5" for r in ROLES
    }
    for path in ALL_ZENOH_FILES:
        cfg = read_config(path)
        assert config_json(cfg, "transport/unicast/lowlatency") is False, path.name
        assert config_json(cfg, "scouting/multicast/enabled") is False, path.name


def test_payload_limits_agree() -> None:
    router_limit = config_json(read_config(ROUTER_CONFIG), "transport/link/rx/max_message_size")
    for path in ALL_ZENOH_FILES:
        assert config_json(read_config(path), "transport/link/rx/max_message_size") == router_limit, path.name
    env = compose_environment("fsd")
    # The worker's own decode cap must not be looser than what the bus can deliver, and a full cloud at
    # the worker's point cap (4 float32 columns) must fit through the router.
    assert int(env["FSD_MAX_BYTES"]) <= router_limit
    assert int(env["FSD_MAX_POINTS"]) * 4 * 4 <= router_limit


def test_tls_router_has_the_same_acl_and_auth_as_the_plain_router() -> None:
    plain, tls = read_config(ROUTER_CONFIG), read_config(ROUTER_TLS_CONFIG)
    for key in ("access_control", "transport/auth", "transport/link/rx", "mode", "adminspace"):
        assert config_json(tls, key) == config_json(plain, key), key
    assert config_json(tls, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert config_json(tls, "transport/link/tls/enable_mtls") is True


@pytest.mark.parametrize("role", ROLES)
def test_client_configs_match_roles_and_tls_variants(role: str) -> None:
    plain = read_config(client_config_path(role))
    tls = read_config(client_config_path(role, tls=True))
    usrpwd = config_json(plain, "transport/auth/usrpwd")
    assert usrpwd["user"] == role
    assert dev_users()[role] == usrpwd["password"], "client password differs from the router dictionary"
    assert config_json(plain, "mode") == "client"
    assert config_json(plain, "connect/timeout_ms") == -1
    assert config_json(plain, "connect/endpoints") == ["tcp/router:7447"]
    assert config_json(tls, "connect/endpoints") == ["tls/router:7447"]
    for key in (
        "transport/auth",
        "transport/link/rx",
        "transport/link/tx/lease",
        "mode",
        "connect/timeout_ms",
    ):
        assert config_json(tls, key) == config_json(plain, key), key
    tls_link = config_json(tls, "transport/link/tls")
    assert tls_link["enable_mtls"] is True and tls_link["connect_certificate"].endswith(f"{role}.pem")


def test_worker_lease_is_short_for_failover() -> None:
    assert config_json(read_config(client_config_path("worker")), "transport/link/tx/lease") <= 3000


def test_acl_roles_match_the_dictionary() -> None:
    acl = config_json(read_config(ROUTER_CONFIG), "access_control")
    users = {u for subject in acl["subjects"] for u in subject.get("usernames", [])}
    assert users == set(ROLES) == set(dev_users())
    rule_ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= rule_ids for p in acl["policies"])
    writes = {
        p["subjects"][0]: {
            k
            for r in acl["rules"]
            if r["id"] in p["rules"] and "ingress" in r["flows"] and "put" in r["messages"]
            for k in r["key_exprs"]
        }
        for p in acl["policies"]
    }
    assert writes == {"publishers": {"lidar/**"}, "workers": {"fsd/**"}, "monitors": set()}


def test_compose_structure() -> None:
    doc = compose_document()
    services = doc["services"]
    assert set(services) == {"router", "fsd", "replay", "monitor"}
    assert services["router"]["image"].startswith("${DEPLOY_ZENOH_IMAGE:-eclipse/zenoh:")
    assert "./zenoh/router.json5:/etc/zenoh/router.json5:ro" in services["router"]["volumes"]
    fsd = services["fsd"]
    assert "container_name" not in fsd and "ports" not in fsd, "fsd must stay scalable (--scale fsd=N)"
    assert "FSD_WORKER_ID" not in fsd["environment"], "a fixed worker id breaks --scale fsd=N"
    assert fsd["healthcheck"]["test"] == ["CMD", "fsd-service", "health", "--this-host"]
    assert fsd["command"] == ["run"]
    assert services["replay"]["command"][:3] == ["publish", "--source", "sim"]
    assert services["monitor"]["command"] == ["echo"]
    for name in ("fsd", "replay", "monitor"):
        env = compose_environment(name)
        assert env["FSD_ZENOH_CONFIG"].startswith("/run/secrets/"), name
        assert "password" not in " ".join(env).lower(), "credentials belong in secret files, not env values"
    for secret in doc["secrets"].values():
        rel = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", secret["file"])
        assert (DEPLOY / rel).is_file(), rel


def test_compose_env_vars_are_real_settings() -> None:
    known = settings_env_vars()
    passthrough = {"OMP_NUM_THREADS", "PYTHONUNBUFFERED", "RUST_LOG"}
    for service, role in (("fsd", None), ("replay", "client"), ("monitor", "client")):
        allowed = known["client"] | passthrough if role else known["worker"] | known["client"] | passthrough
        unknown = set(compose_environment(service)) - allowed
        assert not unknown, f"{service}: {unknown} are not read by service/settings.py"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose binary not installed")
@pytest.mark.parametrize("overlays", OVERLAYS, ids=["base", "tls", "gpu"])
def test_docker_compose_config_validates(overlays: list[str], tmp_path: Path) -> None:
    args = ["docker-compose", "-f", str(COMPOSE_FILE)]
    for overlay in overlays:
        args += ["-f", str(DEPLOY / overlay)]
    # TLS secrets must exist as files for compose to accept them; point the overlay at a scratch directory.
    env = {"PATH": "/usr/bin:/bin", "DEPLOY_TLS_DIR": str(tmp_path)}
    for name in ("ca.pem", "router.pem", "router.key") + tuple(
        f"{r}.{e}" for r in ROLES for e in ("pem", "key")
    ):
        (tmp_path / name).write_text("placeholder\n")
    res = subprocess.run([*args, "config"], capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    resolved = yaml.safe_load(res.stdout)
    assert set(resolved["services"]) == {"router", "fsd", "replay", "monitor"}
    targets = [s["target"] for s in resolved["services"]["fsd"]["secrets"]]
    assert len(targets) == len(set(targets)), f"two secrets mounted at one path: {targets}"


def test_compose_builds_one_image_for_every_service() -> None:
    services = compose_document()["services"]
    assert [name for name, svc in services.items() if "build" in svc] == ["fsd"]
    for name in ("replay", "monitor"):
        assert services[name]["image"] == services["fsd"]["image"], name
        assert services[name]["pull_policy"] == "never", name
    gpu = yaml.safe_load((DEPLOY / "docker-compose.gpu.yml").read_text())["services"]
    assert [name for name, svc in gpu.items() if "build" in svc] == ["fsd"]
    assert gpu["replay"]["image"] == gpu["monitor"]["image"] == gpu["fsd"]["image"]
    assert "FSD_DEVICE" not in gpu["fsd"]["environment"]["FSD_DEVICE"], "the GPU device has its own variable"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose binary not installed")
def test_gpu_overlay_resolves_cuda_with_the_example_env_file(tmp_path: Path) -> None:
    """deploy/.env made from env.example, even with FSD_DEVICE=cpu uncommented, leaves the GPU worker on cuda."""
    env_file = tmp_path / ".env"
    env_file.write_text((DEPLOY / "env.example").read_text() + "\nFSD_DEVICE=cpu\n")
    base = ["docker-compose", "--env-file", str(env_file), "-f", str(COMPOSE_FILE)]
    env = {"PATH": "/usr/bin:/bin"}
    resolved = {}
    for name, extra in (("base", []), ("gpu", ["-f", str(DEPLOY / "docker-compose.gpu.yml")])):
        res = subprocess.run(
            [*base, *extra, "config"], capture_output=True, text=True, timeout=60, env=env, cwd=ROOT
        )
        assert res.returncode == 0, res.stderr
        resolved[name] = yaml.safe_load(res.stdout)["services"]
    assert resolved["base"]["fsd"]["environment"]["FSD_DEVICE"] == "cpu"
    gpu = resolved["gpu"]
    assert gpu["fsd"]["environment"]["FSD_DEVICE"] == "cuda"
    assert gpu["fsd"]["image"] == gpu["replay"]["image"] == gpu["monitor"]["image"] == "fsd-service:cuda"


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = (DEPLOY / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _dockerignored(rel: str) -> bool:
    patterns = [
        ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln.strip() and ln[0] != "#"
    ]
    excluded = False
    for pat in patterns:
        negate = pat.startswith("!")
        pat = pat.lstrip("!").rstrip("/")
        if fnmatch.fnmatch(rel, pat) or fnmatch.fnmatch(rel.split("/")[0], pat):
            excluded = not negate
    return excluded


def test_dockerfile_runs_the_worker_as_non_root_with_a_healthcheck() -> None:
    ins = _dockerfile_instructions()
    final_stage = ins[max(i for i, (w, _) in enumerate(ins) if w == "FROM") :]
    users = [rest for w, rest in final_stage if w == "USER"]
    assert users and not users[-1].startswith(("root", "0")), users
    assert ("ENTRYPOINT", '["fsd-service"]') in final_stage
    assert ("CMD", '["run"]') in final_stage
    health = [rest for w, rest in final_stage if w == "HEALTHCHECK"]
    assert health and health[0].endswith('CMD ["fsd-service", "health", "--this-host"]')
    args = {rest.split("=")[0]: rest.split("=", 1)[1] for w, rest in ins if w == "ARG" and "=" in rest}
    assert args["BASE_IMAGE"].startswith("python:3.11-slim")
    makefile_torch = re.search(r"TORCH_SPEC \?= torch==(\S+)", (ROOT / "Makefile").read_text())
    assert makefile_torch and args["TORCH_VERSION"] == makefile_torch.group(1), (
        "torch pin differs from the Makefile"
    )
    assert "whl/cpu" in args["TORCH_INDEX_URL"]


def test_dockerfile_copies_only_what_exists_and_is_not_dockerignored() -> None:
    copies = [rest.split() for w, rest in _dockerfile_instructions() if w == "COPY" and "--from" not in rest]
    sources = [src for parts in copies for src in parts[:-1]]
    assert {"pyproject.toml", "README.md", "fsd", "service", "schemas"} <= set(sources)
    for src in sources:
        assert (ROOT / src).exists(), src
        assert not _dockerignored(src), f"{src} is copied but excluded by .dockerignore"
    for heavy in (".venv", ".git", "runs", "tests", "benchmarks"):
        assert _dockerignored(heavy), heavy
    assert not _dockerignored("fsd/weights/cpu.pt"), "the shipped weights must reach the image"


def test_deploy_doc_documents_every_env_var() -> None:
    """docs/DEPLOY.md (where the README's Deploy section points) names every FSD_* setting of the worker and tools."""
    readme = (ROOT / "README.md").read_text()
    assert "\n## Deploy" in readme and "docs/DEPLOY.md" in readme[readme.index("\n## Deploy") :], (
        "README's Deploy section must point to docs/DEPLOY.md"
    )
    doc = (ROOT / "docs" / "DEPLOY.md").read_text()
    names = settings_env_vars()
    missing = sorted(n for n in names["worker"] | names["client"] if f"`{n}`" not in doc)
    assert not missing, f"docs/DEPLOY.md lacks {missing}"
    for word in ("--scale fsd=", "docker-compose.tls.yml", "docker-compose.gpu.yml", "DEVELOPMENT"):
        assert word in doc, word
