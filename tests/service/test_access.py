"""API keys, scopes, per-key depth limits and request rates, against a real API process
whose keys come from the real ``svdag keys`` command."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.live_service import Service

from .conftest import mesh_bytes, variant


def keys_cli(data: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "svdag.cli", "keys", "--data", str(data), *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def add_key(data: Path, name: str, *options: str) -> str:
    done = keys_cli(data, "add", name, *options)
    assert done.returncode == 0, done.stderr
    key = done.stdout.strip()
    assert key.startswith("svdag_")
    assert "\n" not in key
    return key


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def key_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A key file of three keys made by ``svdag keys add`` (once: each test copies it)."""
    data = tmp_path_factory.mktemp("keys")
    keys = {
        "reader": add_key(data, "reader", "--scopes", "read"),
        "builder": add_key(data, "builder", "--scopes", "read,build", "--max-depth", "6"),
        "admin": add_key(data, "admin", "--scopes", "admin"),
    }
    return data / "keys.json", keys


@pytest.fixture
def keyed(
    tmp_path: Path, key_file: tuple[Path, dict[str, str]]
) -> Iterator[tuple[Service, dict[str, str]]]:
    data = tmp_path / "data"
    data.mkdir()
    source, keys = key_file
    shutil.copy2(source, data / "keys.json")  # its mode (0600) too
    svc = Service(data, {"SVDAG_PUBLIC_DOCS": "false", "SVDAG_RATE_BUILD": "2"})
    try:
        svc.start_api()
        yield svc, keys
    finally:
        svc.close()


def _upload(svc: Service, key: str | None, depth: int, tag: str = "") -> httpx.Response:
    return svc.http.post(
        "/build",
        files={
            "mesh": ("s.obj", variant("suzanne.obj", tag) if tag else mesh_bytes("suzanne.obj"))
        },
        data={"depth": str(depth)},
        headers=bearer(key) if key else {},
    )


def test_the_key_file_holds_hashes_only(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    text = (svc.data / "keys.json").read_text()
    assert all(key not in text for key in keys.values())
    assert (svc.data / "keys.json").stat().st_mode & 0o077 == 0
    listed = keys_cli(svc.data, "list")
    assert listed.returncode == 0
    assert [line.split("\t")[0] for line in listed.stdout.splitlines()] == [
        "admin",
        "builder",
        "reader",
    ]


def test_no_or_unknown_key_is_401_but_health_is_open(
    keyed: tuple[Service, dict[str, str]],
) -> None:
    svc, _ = keyed
    for headers in ({}, bearer("svdag_" + "x" * 43), {"Authorization": "Basic Zm9vOmJhcg=="}):
        r = svc.http.get("/dags", headers=headers)
        assert r.status_code == 401, r.text
        assert r.headers["content-type"] == "application/problem+json"
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert svc.http.get("/healthz").status_code == 200
    assert svc.http.get("/readyz").status_code in (200, 503)  # no worker here: 503, not 401
    for path in ("/openapi.json", "/docs", "/metrics"):  # SVDAG_PUBLIC_DOCS=false
        assert svc.http.get(path).status_code == 401


def test_scopes(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    assert svc.http.get("/dags", headers=bearer(keys["reader"])).status_code == 200
    assert svc.http.get("/openapi.json", headers=bearer(keys["reader"])).status_code == 200
    r = _upload(svc, keys["reader"], 5)
    assert r.status_code == 403, r.text
    assert 'error="insufficient_scope"' in r.headers["www-authenticate"]
    assert "build" in r.json()["detail"]
    assert _upload(svc, keys["admin"], 5).status_code == 202


def test_a_key_builds_up_to_its_max_depth(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    r = _upload(svc, keys["builder"], 7)
    assert r.status_code == 403, r.text
    assert "up to 6" in r.json()["detail"]
    assert _upload(svc, keys["builder"], 6).status_code == 202


def test_rates_count_per_key(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    assert _upload(svc, keys["admin"], 5, "a").status_code == 202
    assert _upload(svc, keys["admin"], 5, "b").status_code == 202
    r = _upload(svc, keys["admin"], 5, "c")  # two builds a minute (SVDAG_RATE_BUILD=2)
    assert r.status_code == 429, r.text
    assert int(r.headers["retry-after"]) >= 1
    assert "SVDAG_RATE_BUILD" in r.json()["detail"]
    assert _upload(svc, keys["builder"], 5, "d").status_code == 202  # a bucket of its own


def test_revoked_key_is_refused_at_once(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    assert svc.http.get("/dags", headers=bearer(keys["reader"])).status_code == 200
    assert keys_cli(svc.data, "revoke", "reader").returncode == 0
    assert svc.http.get("/dags", headers=bearer(keys["reader"])).status_code == 401
    assert keys_cli(svc.data, "revoke", "reader").returncode == 2


def test_the_openapi_document_declares_the_keys(keyed: tuple[Service, dict[str, str]]) -> None:
    svc, keys = keyed
    doc = svc.http.get("/openapi.json", headers=bearer(keys["reader"])).json()
    assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    build = doc["paths"]["/build"]["post"]
    assert {"401", "403", "429"} <= set(build["responses"])
    assert "security" not in doc["paths"]["/healthz"]["get"]


def test_bad_key_commands_exit_2(tmp_path: Path) -> None:
    data = tmp_path / "data"
    add_key(data, "one")
    for args in (
        ("add", "one"),
        ("add", "two words"),
        ("add", "x", "--scopes", "root"),
        ("add", "y", "--max-jobs", "-1"),
        ("revoke", "nobody"),
    ):
        done = keys_cli(data, *args)
        assert done.returncode == 2, args
        assert done.stdout == ""
        assert done.stderr.startswith("svdag keys: ")


def test_a_rewrite_keeps_the_key_file_mode(tmp_path: Path) -> None:
    """Made 0600; an operator's chmod (a container's user must read it) survives add and revoke."""
    data = tmp_path / "data"
    add_key(data, "one")
    path = data / "keys.json"
    assert path.stat().st_mode & 0o777 == 0o600
    path.chmod(0o644)
    add_key(data, "two")
    assert keys_cli(data, "revoke", "one").returncode == 0
    assert path.stat().st_mode & 0o777 == 0o644


def test_an_open_service_limits_rates_per_address(tmp_path: Path) -> None:
    svc = Service(tmp_path / "data", {"SVDAG_RATE_BUILD": "1"})
    try:
        svc.start_api()
        assert _upload(svc, None, 5, "first").status_code == 202
        r = _upload(svc, None, 5, "second")
        assert r.status_code == 429
        assert "client address" in r.json()["detail"]
        assert svc.http.get("/openapi.json").status_code == 200  # public docs by default
    finally:
        svc.close()
