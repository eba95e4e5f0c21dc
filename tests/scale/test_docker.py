"""docker/: the compose file and the Dockerfile agree with the CLI and the settings.

The quick checks, in ``make test``: both files parse, their commands go through the
real ``svdag`` argument parser, every ``SVDAG_*`` name is a field of
:class:`~svdag_service.settings.Settings`, the build context lets through what the
Dockerfile copies, and the image's health check command runs against a real API.
``tests/docker`` (``make test-docker``) builds the image and runs the stack.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

from svdag.cli import make_parser
from svdag_service.cli.serve import run_serve, run_worker_command
from svdag_service.settings import Settings
from tests.paths import REPO

from .conftest import RedisService

DOCKER = REPO / "docker"


def _compose() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    return doc


def _dockerfile() -> str:
    # join continuation lines
    return re.sub(r"\\\n\s*", " ", (DOCKER / "Dockerfile").read_text())


def _instruction(text: str, name: str) -> list[str]:
    return [m.group(1).strip() for m in re.finditer(rf"^{name}\s+(.*)$", text, re.MULTILINE)]


def _settings_of(env: dict[str, str]) -> Settings:
    """The settings these ``SVDAG_*`` variables give (every name must be a field)."""
    fields = set(Settings.model_fields)
    values = {}
    for name, value in env.items():
        assert name.startswith("SVDAG_"), name
        field = name.removeprefix("SVDAG_").lower()
        assert field in fields, f"{name} is not a setting ({sorted(fields)})"
        values[field] = value
    return Settings.model_validate(values)


def test_compose_parses_with_api_two_workers_redis_and_a_shared_volume() -> None:
    doc = _compose()
    services = doc["services"]
    assert set(services) == {"api", "worker", "redis"}
    assert services["worker"]["deploy"]["replicas"] == 2
    assert "store" in doc["volumes"]
    for name in ("api", "worker"):
        svc = services[name]
        assert svc["build"]["dockerfile"] == "docker/Dockerfile"
        assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).is_file()
        data = svc["environment"]["SVDAG_DATA"]
        assert f"store:{data}" in svc["volumes"], "api and workers share the store volume"
        assert svc["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "redis-cli" in services["redis"]["healthcheck"]["test"]


def test_compose_commands_parse_with_the_cli() -> None:
    services = _compose()["services"]
    expected = {"api": run_serve, "worker": run_worker_command}
    for name, func in expected.items():
        command = services[name]["command"]
        assert command[0] == "svdag"
        args = make_parser().parse_args(command[1:])
        assert args.func is func, name
    api = make_parser().parse_args(services["api"]["command"][1:])
    assert api.workers == 0  # the workers are their own containers
    published = services["api"]["ports"][0].split(":")[-1]
    assert str(api.port) == published == services["api"]["environment"]["SVDAG_PORT"]


def test_compose_environment_names_are_settings() -> None:
    services = _compose()["services"]
    for name in ("api", "worker"):
        env = {k: str(v) for k, v in services[name]["environment"].items()}
        settings = _settings_of(env)
        assert settings.queue_url is not None
        host_port = settings.queue_url.removeprefix("redis://").split("/")[0]
        host, port = host_port.split(":")
        assert host in services, f"SVDAG_QUEUE_URL names {host}, not a compose service"
        assert port == "6379"


def _build_args(text: str) -> dict[str, str]:
    return dict(a.split("=", 1) for a in _instruction(text, "ARG") if "=" in a)


def test_dockerfile_slim_base_non_root_healthcheck_and_commands() -> None:
    text = _dockerfile()
    stages = _instruction(text, "FROM")
    assert stages[-1] == "${BASE_IMAGE}", "the image is the base (the build stages are not)"
    base = _build_args(text)["BASE_IMAGE"]
    assert re.fullmatch(r"python:3\.1[1-9]-slim(-\w+)?", base), base
    users = _instruction(text, "USER")
    assert users
    assert users[-1] not in ("root", "0")
    env: dict[str, str] = {}
    for line in _instruction(text, "ENV"):
        env.update(dict(re.findall(r"(\w+)=(\S+)", line)))
    _settings_of({k: v for k, v in env.items() if k.startswith("SVDAG_")})
    (cmd,) = _instruction(text, "CMD")
    argv = json.loads(cmd)
    assert argv[0] == "svdag"
    assert make_parser().parse_args(argv[1:]).func is run_serve
    assert "['optional-dependencies']['server']" in text  # PoCL: pyopencl[pocl], server extra
    pyproject = (REPO / "pyproject.toml").read_text()
    assert "pyopencl[pocl]" in pyproject


def _copied_sources(text: str) -> list[str]:
    """The build-context paths the Dockerfile's ``COPY`` lines name (not ``--from``)."""
    sources = []
    for line in _instruction(text, "COPY"):
        words = line.split()
        if not any(w.startswith("--from=") for w in words):
            sources += [w for w in words[:-1] if not w.startswith("--")]
    return sources


def test_the_build_context_holds_what_the_dockerfile_copies_and_no_more() -> None:
    ignore = [
        line.strip()
        for line in (DOCKER / "Dockerfile.dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert ignore[0] == "**", "everything is left out but what is let through"
    allowed = {line[1:].rstrip("/") for line in ignore if line.startswith("!")}
    sources = _copied_sources(_dockerfile())
    assert sources
    for path in sources:
        assert (REPO / path).exists(), f"COPY {path}: not in the repository"
        assert path.rstrip("/") in allowed, f"COPY {path}: left out by the .dockerignore"
    assert "**/__pycache__" in ignore


def _healthcheck_argv() -> list[str]:
    (line,) = _instruction(_dockerfile(), "HEALTHCHECK")
    argv: list[str] = json.loads(line.split(" CMD ", 1)[1])
    assert argv[0] == "python"
    assert "/readyz" in argv[-1]
    return [sys.executable, *argv[1:]]


def test_healthcheck_command_follows_readyz(tmp_path: Path, redis_url: str) -> None:
    svc = RedisService(tmp_path / "data", redis_url)
    argv = _healthcheck_argv()
    env = {**os.environ, "SVDAG_PORT": str(svc.port)}
    try:
        svc.start_api()
        unready = subprocess.run(argv, env=env, capture_output=True, timeout=30)
        assert unready.returncode != 0  # no worker yet: /readyz is 503
        svc.start_worker()
        ready = subprocess.run(argv, env=env, capture_output=True, timeout=30)
        assert ready.returncode == 0, ready.stderr
    finally:
        svc.close()


def test_the_exposed_api_reads_host_made_keys_from_a_read_only_folder() -> None:
    doc = _compose()
    api = doc["services"]["api"]
    assert "--host" in api["command"]
    assert "0.0.0.0" in api["command"]  # needs keys
    keys = PurePosixPath(api["environment"]["SVDAG_KEYS_FILE"])
    mounts = [v.rsplit(":", 2) for v in api["volumes"]]
    (source, _, mode) = next(
        m for m in mounts if len(m) == 3 and PurePosixPath(m[1]) == keys.parent
    )
    assert mode == "ro"
    assert source == "${KEYS_DIR:-./keys}"  # docker/keys beside the compose file
    assert "docker/keys/" in (REPO / ".gitignore").read_text().splitlines()  # never committed
    assert "secrets" not in doc  # a file secret is a bind of one inode: a rewrite is missed
