"""docker/: the compose file and the Dockerfile agree with the CLI and the settings.

No Docker engine runs here, so the images are not built: these tests parse both
files, run their commands through the real ``svdag`` argument parser, check every
``SVDAG_*`` name against :class:`~svdag_service.settings.Settings`, and run the
image's health check command against a real API.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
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


def test_dockerfile_slim_base_non_root_healthcheck_and_commands() -> None:
    text = _dockerfile()
    (base,) = _instruction(text, "FROM")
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
    for src in _instruction(text, "COPY"):
        for path in src.split()[:-1]:
            assert (REPO / path).exists(), f"COPY {path}: not in the repository"
    assert '".[server]"' in text  # PoCL from the pyopencl[pocl] wheels of the server extra
    pyproject = (REPO / "pyproject.toml").read_text()
    assert "pyopencl[pocl]" in pyproject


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


def test_the_exposed_api_gets_its_keys_as_a_secret() -> None:
    doc = _compose()
    api = doc["services"]["api"]
    assert "--host" in api["command"]
    assert "0.0.0.0" in api["command"]  # needs keys
    keys = api["environment"]["SVDAG_KEYS_FILE"]
    assert keys == "/run/secrets/svdag_keys"
    assert api["secrets"] == ["svdag_keys"]
    assert doc["secrets"]["svdag_keys"]["file"] == "./keys.json"
    assert "docker/keys.json" in (REPO / ".gitignore").read_text()  # never committed
