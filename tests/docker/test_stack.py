"""docker/ built and run: the image, and compose's Redis, API and two workers.

Everything goes through the published port with the Python client and a key made on
the host, as an operator would: the health check, a build that matches the host's
bytes, the non-root user, the keys, the metrics, a worker container killed in the
middle of a depth-13 build, and the store across ``down`` and ``up``. ``make
test-docker`` runs these (``make test`` leaves them out: marker ``docker``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

import svdag
from svdag.format import read_header
from tests.paths import MESHES

from .conftest import Images, keys_command
from .stack import FIGURES, Stack

pytestmark = [pytest.mark.docker, pytest.mark.timeout(3600)]

BUNNY = MESHES / "stanford_bunny.obj"
WAIT = 900.0
"""Longest wait for any build: an upper bound, not a speed."""


def _client(stack: Stack, key: str) -> svdag.Client:
    return svdag.Client(stack.url, token=key)


def _uid(pid: int) -> int:
    """The real uid of the host process ``pid`` (a container's main process)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Uid:"):
            return int(line.split()[1])
    raise AssertionError(f"no Uid line for {pid}")


def test_the_api_turns_healthy_and_every_container_runs_as_svdag(stack: Stack) -> None:
    (api,) = stack.containers("api")
    FIGURES["api healthy after ready (s)"] = f"{stack.wait_healthy(api):.1f}"
    workers = stack.containers("worker")
    assert len(workers) == 2
    for container in (api, *workers):
        doc = stack.inspect(container)
        assert doc["Config"]["User"] == "svdag"
        assert _uid(doc["State"]["Pid"]) == 10001, container


def test_the_image_holds_the_linker_pocl_needs_but_no_compiler_or_build_leftovers(
    stack: Stack,
) -> None:
    (api,) = stack.containers("api")
    probe = (
        "command -v ld >/dev/null || echo 'no ld'; "
        "for c in gcc cc c++ g++ cc1 clang; do command -v $c; done; "
        "ls -d /src /wheels /root/.cache/pip /home/svdag/.cache/pip /var/lib/apt/lists/*deb* "
        "/usr/include/stdio.h 2>/dev/null; true"
    )
    out = stack.docker.run("exec", api, "sh", "-c", probe).stdout
    assert out.strip() == "", f"the image holds: {out}"


def test_the_host_ca_bundle_is_in_no_layer(stack: Stack, images: Images) -> None:
    """Certificates the host trusts beyond the image's own (a proxy's CA) appear nowhere."""
    host = _pem_blocks(Path("/etc/ssl/certs/ca-certificates.crt"))
    (api,) = stack.containers("api")
    cat = stack.docker.run("exec", api, "cat", "/etc/ssl/certs/ca-certificates.crt")
    extra = host - _pem_set(cat.stdout)
    lines = [block.splitlines()[len(block.splitlines()) // 2] for block in extra]
    for line in lines:
        found = stack.docker.run(
            "exec", "-u", "root", api, "grep", "-rlsF", line, "/etc", "/opt", "/usr", "/home",
            "/root", "/var", "/tmp", check=False, timeout=600,
        )  # fmt: skip
        assert found.stdout == "", f"a host certificate is in the image: {found.stdout}"
    history = stack.docker.run("history", "--no-trunc", images.svdag).stdout
    assert all(line not in history for line in lines)


def _pem_blocks(path: Path) -> set[str]:
    return _pem_set(path.read_text()) if path.is_file() else set()


def _pem_set(text: str) -> set[str]:
    blocks = text.split("-----BEGIN CERTIFICATE-----")[1:]
    return {b.split("-----END CERTIFICATE-----")[0].strip() for b in blocks}


def test_the_published_api_needs_the_host_made_keys(stack: Stack, keys: tuple[Path, str]) -> None:
    folder, admin = keys
    assert httpx.get(f"{stack.url}/dags", timeout=30).status_code == 401
    assert httpx.get(f"{stack.url}/healthz", timeout=30).status_code == 200
    (api,) = stack.containers("api")
    mounts = {m["Destination"]: m for m in stack.inspect(api)["Mounts"]}
    assert mounts["/run/svdag/keys"]["RW"] is False
    with _client(stack, admin) as client:
        assert isinstance(client.list(), list)
    reader = keys_command(folder, "add", "reader", "--scopes", "read")  # on the running stack
    headers = {"Authorization": f"Bearer {reader}"}
    assert httpx.get(f"{stack.url}/dags", headers=headers, timeout=30).status_code == 200
    keys_command(folder, "revoke", "reader")
    assert httpx.get(f"{stack.url}/dags", headers=headers, timeout=30).status_code == 401


def _host_build(images: Images, mesh: Path, depth: int, out: Path) -> bytes:
    """``svdag build`` on the host, from the same committed tree as the image."""
    tree = images.tree
    path = os.pathsep.join(str(tree / p) for p in ("client", "opencl", "service"))
    subprocess.run(
        [sys.executable, "-m", "svdag.cli", "build", str(mesh), "-d", str(depth), "-o", str(out)],
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        timeout=WAIT,
        check=True,
    )
    return out.read_bytes()


def test_a_depth_10_build_downloads_the_host_builds_bytes(
    stack: Stack, images: Images, keys: tuple[Path, str], tmp_path: Path
) -> None:
    with _client(stack, keys[1]) as client:
        job = client.build(BUNNY, depth=10, wait=False)
        served = job.download(tmp_path / "served.svdag", timeout=WAIT).read_bytes()
    assert served == _host_build(images, BUNNY, 10, tmp_path / "host.svdag")


def _gauge(stack: Stack, name: str) -> float | None:
    for line in httpx.get(f"{stack.url}/metrics", timeout=30).text.splitlines():
        if line.startswith(f"{name} "):
            return float(line.split()[1])
    return None


def test_metrics_count_both_workers(stack: Stack) -> None:
    deadline = time.monotonic() + 120
    while _gauge(stack, "svdag_workers") != 2:
        assert time.monotonic() < deadline, f"svdag_workers = {_gauge(stack, 'svdag_workers')}"
        time.sleep(1)


def _wait_building(client: svdag.Client, job_id: str) -> None:
    """Until the job is past loading: voxelizing or later, not yet done."""
    deadline = time.monotonic() + WAIT
    job = client.job(job_id)
    while job.status != "running" or job.stage in ("", "queued", "starting", "load"):
        assert job.status in ("queued", "running"), job
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
        job.refresh()


def test_a_worker_killed_mid_build_leaves_its_job_to_the_other_replica(
    stack: Stack, keys: tuple[Path, str], tmp_path: Path
) -> None:
    workers = set(stack.containers("worker"))
    with _client(stack, keys[1]) as client:
        job = client.build(BUNNY, depth=13, wait=False)
        _wait_building(client, job.id)
        victim = stack.job_worker(job.id)
        assert any(w.startswith(victim) for w in workers), (victim, workers)
        stack.docker.run("kill", victim)
        killed = time.monotonic()
        path = job.download(tmp_path / "d13.svdag", timeout=WAIT)
        FIGURES["depth-13 job done after the kill (s)"] = f"{time.monotonic() - killed:.0f}"
    claims = [e for e in stack.job_history(job.id) if e["ev"] == "claim"]
    events = [e["ev"] for e in stack.job_history(job.id)]
    assert events == ["claim", "expired", "claim", "done"], events
    assert claims[0]["worker"].startswith(victim)
    assert not claims[1]["worker"].startswith(victim)
    assert stack.redis("HGET", f"svdag:job:{job.id}", "completions") == "1"
    with path.open("rb") as f:
        header, _ = read_header(f.read(1 << 20))
    assert header["depth"] == 13


def test_the_store_survives_down_and_up(
    stack: Stack, keys: tuple[Path, str], tmp_path: Path
) -> None:
    with _client(stack, keys[1]) as client:
        job = client.build(MESHES / "suzanne.obj", depth=8, wait=False)
        before = job.download(tmp_path / "before.svdag", timeout=WAIT).read_bytes()
    stack.down()  # the volumes stay
    FIGURES["up to ready, again (s)"] = f"{stack.up():.1f}"
    with _client(stack, keys[1]) as client:
        assert client.job(job.id).status == "done"
        after = client.download(job.id, tmp_path / "after.svdag").read_bytes()
    assert after == before
