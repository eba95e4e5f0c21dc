"""Cancelling jobs, removing DAGs, ownership, per-key limits and ``svdag serve``'s refusal
to serve openly on a reachable address, against real API and worker processes."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from svdag import format as svdag_format
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.jobs.models import Job, JobStatus
from svdag_service.settings import Settings
from svdag_service.storage.store import StoredDag
from svdag_service.worker.messages import BuildRequest
from svdag_service.worker.process import Outcome, Tick
from svdag_service.worker.worker import Worker
from tests.live_service import BASE_ENV, Service, free_port

from .conftest import builder_of, mesh_bytes, variant
from .test_access import add_key, bearer

SUZANNE_DEPTH = 5
STOP_SECONDS = 10.0
"""Loose bound on a cancelled running build's stop: the heartbeat ticks at least every
second; the rest is slack for a busy machine."""


def _upload(
    svc: Service, content: bytes, key: str | None = None, depth: int = SUZANNE_DEPTH
) -> httpx.Response:
    return svc.http.post(
        "/build",
        files={"mesh": ("m.obj", content)},
        data={"depth": str(depth)},
        headers=bearer(key) if key else {},
    )


def _queued(
    svc: Service, content: bytes, key: str | None = None, depth: int = SUZANNE_DEPTH
) -> str:
    r = _upload(svc, content, key, depth)
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "queued"
    job_id: str = r.json()["id"]
    return job_id


def _wait(svc: Service, job_id: str, key: str | None = None) -> dict[str, Any]:
    """The job once it has ended (done, failed or cancelled)."""
    deadline = time.monotonic() + 600
    while True:
        job: dict[str, Any] = svc.http.get(f"/jobs/{job_id}", headers=_auth(key)).json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job
        assert time.monotonic() < deadline, f"job {job_id} still {job}\n{svc.logs()}"
        time.sleep(0.1)


def _auth(key: str | None) -> dict[str, str]:
    return bearer(key) if key else {}


def _dag_ids(svc: Service, key: str) -> set[str]:
    r = svc.http.get("/dags", headers=bearer(key))
    assert r.status_code == 200, r.text
    return {item["id"] for item in r.json()["items"]}


def _stored(svc: Service, dag_id: str) -> bool:
    return (svc.data / "dags" / dag_id[:2] / dag_id).exists()


def _alive(pid: int) -> bool:
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


# ---------------------------------------------------------------- cancelling jobs


def test_cancel_a_queued_job_then_upload_it_again(fresh_service: Service) -> None:
    svc = fresh_service
    mesh = mesh_bytes("suzanne.obj")
    job_id = _queued(svc, mesh)
    assert (svc.data / "uploads" / job_id).is_file()
    r = svc.http.delete(f"/jobs/{job_id}")
    assert r.status_code == 200, r.text
    assert r.json()["id"] == job_id
    assert r.json()["status"] == "cancelled"
    assert svc.http.get(f"/jobs/{job_id}").json()["status"] == "cancelled"
    r = svc.http.get(f"/dag/{job_id}")
    assert r.status_code == 404, r.text
    assert "cancelled" in r.json()["detail"], r.text
    assert not (svc.data / "uploads" / job_id).exists()
    assert svc.http.delete(f"/jobs/{job_id}").status_code == 409  # cancelled already
    assert _queued(svc, mesh) == job_id  # the same content address, queued anew
    svc.start_worker()
    done = _wait(svc, job_id)
    assert done["status"] == "done", done
    assert svc.http.get(f"/dag/{job_id}").status_code == 200
    r = svc.http.delete(f"/jobs/{job_id}")
    assert r.status_code == 409, r.text
    assert "done" in r.json()["detail"], r.text
    r = svc.http.delete("/jobs/" + "0" * 64)
    assert r.status_code == 404, r.text
    # an open API: every caller may remove a DAG, and then its job is forgotten
    assert svc.http.delete(f"/dag/{job_id}").status_code == 204
    assert svc.http.get(f"/dag/{job_id}").status_code == 404
    assert svc.http.get(f"/jobs/{job_id}").status_code == 404
    assert not _stored(svc, job_id)
    assert svc.http.delete(f"/dag/{job_id}").status_code == 404


def test_cancel_a_running_build(fresh_service: Service) -> None:
    svc = fresh_service
    worker = svc.start_worker()
    slow = _upload(svc, variant("stanford_bunny.obj", "cancel"), depth=12).json()["id"]
    quick = _queued(svc, variant("suzanne.obj", "after-cancel"))
    svc.wait_running(slow)
    builder = builder_of(worker.pid)
    started = time.monotonic()
    r = svc.http.delete(f"/jobs/{slow}")
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled"
    while _alive(builder):
        assert time.monotonic() - started < STOP_SECONDS, "the cancelled build went on"
        time.sleep(0.05)
    done = _wait(svc, quick)
    assert done["status"] == "done", done
    assert done["attempts"] == 1
    assert worker.poll() is None
    assert builder_of(worker.pid) != builder  # a fresh builder child built the next job
    job = svc.http.get(f"/jobs/{slow}").json()
    assert job["status"] == "cancelled", job
    assert not (svc.data / "uploads" / slow).exists()
    assert not _stored(svc, slow)
    r = svc.http.get(f"/dag/{slow}")
    assert r.status_code == 404, r.text
    assert "cancelled" in r.json()["detail"], r.text


def test_a_build_cancelled_and_uploaded_again_at_once_is_built(fresh_service: Service) -> None:
    svc = fresh_service
    svc.start_worker()
    mesh = variant("stanford_bunny.obj", "cancel-then-again")
    job_id = _upload(svc, mesh, depth=12).json()["id"]
    svc.wait_running(job_id)
    assert svc.http.delete(f"/jobs/{job_id}").status_code == 200
    r = _upload(svc, mesh, depth=12)  # before the worker's next heartbeat, most likely
    assert r.status_code == 202, r.text
    assert r.json()["id"] == job_id
    done = _wait(svc, job_id)
    assert done["status"] == "done", done
    assert svc.http.get(f"/dag/{job_id}").status_code == 200


def _worker_with_a_job(settings: Settings, job_id: str) -> tuple[Worker, Job, bytes]:
    """A worker (not started) whose state holds one queued depth-2 job with its upload,
    and a tiny valid DAG to hand it as its build's result."""
    worker = Worker(settings)
    job = Job(id=job_id, status=JobStatus.QUEUED, options={"depth": 2, "type": "obj"})
    worker.state.create(job)
    (settings.uploads_dir / job.id).write_bytes(mesh_bytes("suzanne.obj"))
    dag = svdag_format.encode(
        dag_from_voxels(np.zeros((1, 3), np.int64), 2),
        voxels=1,
        origin=(0.0, 0.0, 0.0),
        voxel_size=1.0,
    )
    return worker, job, dag


@pytest.mark.parametrize("when", ["before its store", "while it is stored"])
def test_a_build_cancelled_as_it_ends_leaves_no_dag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, when: str
) -> None:
    """Cancelled after the build's last heartbeat (before its DAG is stored, or before the
    job completes): the DAG the builder sent is not kept (no job would account for it)."""
    settings = Settings(data=tmp_path / "data")
    worker, job, dag = _worker_with_a_job(settings, "c" * 64)

    def cancel() -> None:
        cancelled = worker.state.cancel(job.id)
        assert cancelled is not None
        assert cancelled.changed

    def built(
        request: BuildRequest, timeout: float, tick: Tick, tick_seconds: float, reason: str
    ) -> Outcome:
        if when == "before its store":
            cancel()
        return Outcome("done", data=dag)

    put = worker.store.put

    def put_then_cancel(dag_id: str, data: bytes, meta: dict[str, Any]) -> StoredDag:
        stored = put(dag_id, data, meta)
        cancel()
        return stored

    monkeypatch.setattr(worker.builder, "alive", lambda: True)  # no child: nothing to build
    monkeypatch.setattr(worker.builder, "run", built)
    if when == "while it is stored":
        monkeypatch.setattr(worker.store, "put", put_then_cancel)
    worker.handle(job.id)
    after = worker.state.get(job.id)
    assert after is not None
    assert after.status == JobStatus.CANCELLED
    assert not worker.store.has(job.id)
    assert not (settings.uploads_dir / job.id).exists()


# ---------------------------------------------------------------- keys: ownership


@pytest.fixture
def keyed(tmp_path: Path) -> Iterator[tuple[Service, dict[str, str]]]:
    """An API with keys a, b, c (read, build) and admin; no worker yet."""
    data = tmp_path / "data"
    keys = {name: add_key(data, name) for name in ("a", "b", "c")}
    keys["admin"] = add_key(data, "admin", "--scopes", "admin")
    svc = Service(data)
    try:
        svc.start_api()
        yield svc, keys
    finally:
        svc.close()


def test_only_a_jobs_owner_or_an_admin_cancels_it(
    keyed: tuple[Service, dict[str, str]],
) -> None:
    svc, keys = keyed
    mine = _queued(svc, variant("suzanne.obj", "a-own"), keys["a"])
    r = svc.http.delete(f"/jobs/{mine}", headers=bearer(keys["b"]))
    assert r.status_code == 403, r.text
    assert svc.http.get(f"/jobs/{mine}").status_code == 401  # keys configured: no key, 401
    assert svc.http.delete(f"/jobs/{mine}").status_code == 401
    r = svc.http.delete(f"/jobs/{mine}", headers=bearer(keys["admin"]))
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled", r.text
    again = _queued(svc, variant("suzanne.obj", "a-own-2"), keys["a"])
    r = svc.http.delete(f"/jobs/{again}", headers=bearer(keys["a"]))
    assert r.status_code == 200, r.text
    r = svc.http.delete("/jobs/" + "f" * 64, headers=bearer(keys["a"]))
    assert r.status_code == 404, r.text


def test_owners_share_a_dag_until_the_last_one_deletes_it(
    keyed: tuple[Service, dict[str, str]],
) -> None:
    svc, keys = keyed
    mesh = mesh_bytes("suzanne.obj")
    dag_id = _queued(svc, mesh, keys["a"])
    r = _upload(svc, mesh, keys["b"])
    assert r.status_code == 202, r.text
    assert r.json()["id"] == dag_id, r.text
    svc.start_worker()
    assert _wait(svc, dag_id, keys["a"])["status"] == "done"
    assert dag_id in _dag_ids(svc, keys["a"])
    assert dag_id in _dag_ids(svc, keys["b"])
    assert dag_id not in _dag_ids(svc, keys["c"])
    assert dag_id in _dag_ids(svc, keys["admin"])
    r = svc.http.delete(f"/dag/{dag_id}", headers=bearer(keys["c"]))
    assert r.status_code == 403, r.text
    assert svc.http.delete(f"/dag/{dag_id}", headers=bearer(keys["a"])).status_code == 204
    assert dag_id not in _dag_ids(svc, keys["a"])
    assert dag_id in _dag_ids(svc, keys["b"])
    assert svc.http.get(f"/dag/{dag_id}", headers=bearer(keys["b"])).status_code == 200
    r = svc.http.delete(f"/dag/{dag_id}", headers=bearer(keys["a"]))
    assert r.status_code == 403, r.text  # a gave it up: not an owner any more
    assert svc.http.delete(f"/dag/{dag_id}", headers=bearer(keys["b"])).status_code == 204
    assert svc.http.get(f"/dag/{dag_id}", headers=bearer(keys["b"])).status_code == 404
    assert not _stored(svc, dag_id)
    assert dag_id not in _dag_ids(svc, keys["admin"])
    r = svc.http.delete(f"/dag/{dag_id}", headers=bearer(keys["admin"]))
    assert r.status_code == 404, r.text
    # and an admin removes a DAG that others own
    other = _queued(svc, variant("suzanne.obj", "admin-removes"), keys["c"])
    assert _wait(svc, other, keys["c"])["status"] == "done"
    assert svc.http.delete(f"/dag/{other}", headers=bearer(keys["admin"])).status_code == 204
    assert svc.http.get(f"/dag/{other}", headers=bearer(keys["c"])).status_code == 404
    assert not _stored(svc, other)
    assert other not in _dag_ids(svc, keys["c"])


def test_a_dag_being_downloaded_is_not_removed(
    keyed: tuple[Service, dict[str, str]],
) -> None:
    svc, keys = keyed
    # depth 12: a DAG of megabytes, more than the socket's buffers take while unread
    dag_id = _queued(svc, variant("stanford_bunny.obj", "served"), keys["a"], 12)
    svc.start_worker()
    done = _wait(svc, dag_id, keys["a"])
    assert done["status"] == "done", done
    admin = bearer(keys["admin"])
    with svc.http.stream("GET", f"/dag/{dag_id}", headers=bearer(keys["b"])) as download:
        assert download.status_code == 200
        for removal in (admin, bearer(keys["a"])):  # the last owner or an admin
            r = svc.http.delete(f"/dag/{dag_id}", headers=removal)
            assert r.status_code == 409, r.text
            assert "right now" in r.json()["detail"], r.text
        data = download.read()
    assert len(data) == done["dag_bytes"]
    assert svc.http.delete(f"/dag/{dag_id}", headers=admin).status_code == 204
    assert not _stored(svc, dag_id)


# ---------------------------------------------------------------- keys: limits


def test_a_key_with_max_jobs_waits_for_its_jobs(tmp_path: Path) -> None:
    data = tmp_path / "data"
    key = add_key(data, "one-at-a-time", "--max-jobs", "1")
    svc = Service(data)
    try:
        svc.start_api()
        first = _queued(svc, variant("suzanne.obj", "max-jobs-1"), key)
        r = _upload(svc, variant("suzanne.obj", "max-jobs-2"), key)
        assert r.status_code == 429, r.text
        assert int(r.headers["retry-after"]) >= 1
        assert "one-at-a-time" in r.json()["detail"]
        assert svc.http.delete(f"/jobs/{first}", headers=bearer(key)).status_code == 200
        _queued(svc, variant("suzanne.obj", "max-jobs-2"), key)
    finally:
        svc.close()


def test_a_key_over_its_stored_bytes_removes_a_dag_to_build(tmp_path: Path) -> None:
    data = tmp_path / "data"
    key = add_key(data, "tight", "--max-stored-bytes", "1")
    svc = Service(data)
    try:
        svc.start_api()
        first = _queued(svc, variant("suzanne.obj", "quota-1"), key)
        svc.start_worker()
        assert _wait(svc, first, key)["status"] == "done"
        r = _upload(svc, variant("suzanne.obj", "quota-2"), key)
        assert r.status_code == 403, r.text
        assert "quota" in r.json()["detail"], r.text
        assert svc.http.delete(f"/dag/{first}", headers=bearer(key)).status_code == 204
        second = _queued(svc, variant("suzanne.obj", "quota-2"), key)
        assert _wait(svc, second, key)["status"] == "done"
    finally:
        svc.close()


# ---------------------------------------------------------------- svdag serve


def _serve(data: Path, port: int, *options: str) -> list[str]:
    return [
        sys.executable, "-m", "svdag.cli", "serve", "--host", "0.0.0.0", "--port", str(port),
        "--data", str(data), "--workers", "0", *options,
    ]  # fmt: skip


def _serve_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SVDAG_")}
    return {**env, **BASE_ENV}


def _probe(proc: subprocess.Popen[bytes], url: str) -> httpx.Response:
    """The first answer of the API at ``url`` (it is starting)."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"svdag serve exited with {proc.returncode}"
        try:
            return httpx.get(url, timeout=10)
        except httpx.TransportError:
            time.sleep(0.1)
    raise AssertionError(f"svdag serve did not answer {url}")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_serve_refuses_a_reachable_host_without_keys(tmp_path: Path) -> None:
    data = tmp_path / "data"
    done = subprocess.run(
        _serve(data, free_port()),
        env=_serve_env(),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert "svdag keys add" in lines[0], done.stderr


@pytest.mark.parametrize("mode", ["no-auth", "keys"])
def test_serve_on_a_reachable_host(tmp_path: Path, mode: str) -> None:
    data = tmp_path / "data"
    port = free_port()
    options = ["--no-auth"] if mode == "no-auth" else []
    if mode == "keys":
        add_key(data, "someone")
    proc = subprocess.Popen(
        _serve(data, port, *options),
        env=_serve_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        assert _probe(proc, f"{base}/healthz").status_code == 200
        expected = 200 if mode == "no-auth" else 401
        assert httpx.get(f"{base}/dags", timeout=10).status_code == expected
    finally:
        _stop(proc)


def test_a_dag_slow_to_store_keeps_its_lease(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Storing a large DAG (its check, hash and sync) can outlast a lease: the worker renews
    the lease meanwhile, so that its own maintenance does not queue the job again."""
    settings = Settings(data=tmp_path / "data", lease_seconds=2.0)
    worker, job, dag = _worker_with_a_job(settings, "d" * 64)
    renewals: list[str] = []
    heartbeat = worker.state.heartbeat

    def counted(*args: Any) -> bool:
        renewals.append(args[1])
        return heartbeat(*args)

    put = worker.store.put

    def slow_put(dag_id: str, data: bytes, meta: dict[str, Any]) -> StoredDag:
        before = len(renewals)
        deadline = time.monotonic() + 60
        while len(renewals) <= before + 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(renewals) > before + 2, "the lease was not renewed while the DAG was stored"
        worker.maintain_once(time.time() + 0.5 * settings.lease_seconds)
        return put(dag_id, data, meta)

    def built(
        request: BuildRequest, timeout: float, tick: Tick, tick_seconds: float, reason: str
    ) -> Outcome:
        return Outcome("done", data=dag)

    monkeypatch.setattr(worker.state, "heartbeat", counted)
    monkeypatch.setattr(worker.builder, "alive", lambda: True)  # no child: nothing to build
    monkeypatch.setattr(worker.builder, "run", built)
    monkeypatch.setattr(worker.store, "put", slow_put)
    worker.handle(job.id)
    after = worker.state.get(job.id)
    assert after is not None
    assert after.status == JobStatus.DONE, after
    assert worker.store.has(job.id)
