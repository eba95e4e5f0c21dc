"""Two API processes and three workers on one Redis queue, one worker SIGKILLed mid-build."""

from __future__ import annotations

import os
import re
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx

from svdag import format as svdag_format
from svdag_service.jobs.redis_state import RedisJobState

from ..service.conftest import mesh_bytes, variant
from .conftest import RedisService

# (mesh, depth) of the 40 small builds; each gets a unique comment, so a unique id.
_SMALL = [("suzanne.obj", 4), ("suzanne.obj", 5), ("teapot.obj", 5), ("suzanne.obj", 6)]
_VICTIM = ("stanford_bunny.obj", 11)  # long enough to be killed in the middle


def _lease_intervals_disjoint(events: list[dict[str, Any]]) -> bool:
    """Whether a job's lease events never show two leases open at once."""
    open_token: str | None = None
    for e in events:
        if e["ev"] == "claim":
            if open_token is not None:
                return False
            open_token = e["token"]
        else:
            if e["token"] != open_token:
                return False
            open_token = None
    return open_token is None


def _metric(text: str, name: str, labels: str = "") -> float:
    pattern = re.escape(name + (f"{{{labels}}}" if labels else "")) + r" ([0-9.e+-]+)$"
    match = re.search(pattern, text, re.MULTILINE)
    assert match, f"{name}{{{labels}}} missing from\n{text}"
    return float(match.group(1))


def _wait_running_stage(svc: RedisService, job_id: str, timeout: float = 300) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job: dict[str, Any] = svc.http.get(f"/jobs/{job_id}").json()
        if job["status"] == "running" and job["stage"] in ("voxelize", "reduce"):
            return job
        assert job["status"] in ("queued", "running"), job
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} did not start building\n{svc.logs()}")


def test_two_apis_three_workers_forty_builds_one_worker_killed(
    tmp_path: Path, redis_url: str
) -> None:
    data = tmp_path / "data"
    env = {"SVDAG_LOG_LEVEL": "info"}
    a = RedisService(data, redis_url, env)
    b = RedisService(data, redis_url, env)
    state = RedisJobState(redis_url)
    try:
        a.start_api()
        b.start_api()
        workers = [a.start_worker(wait=False), a.start_worker(wait=False)]
        workers.append(b.start_worker(wait=False))
        a.wait_workers(workers)
        assert a.http.get("/readyz").status_code == 200
        assert "3 workers" in b.http.get("/readyz").json()["checks"]["opencl"]

        victim_data = variant(_VICTIM[0], "victim")
        victim = a.upload(victim_data, "bunny.obj", depth=_VICTIM[1])
        assert victim.status_code == 202, victim.text
        victim_id = victim.json()["id"]

        uploads: list[tuple[RedisService, bytes, str, int]] = []
        for i in range(39):
            mesh, depth = _SMALL[i % len(_SMALL)]
            uploads.append((a if i % 2 else b, variant(mesh, f"scale{i}"), mesh, depth))

        def submit(item: tuple[RedisService, bytes, str, int]) -> httpx.Response:
            svc, content, name, depth = item
            return svc.upload(content, name, depth=depth)

        # The first 8 go to both APIs at once: one id and one build each. While the
        # uploads go on, the victim's worker is killed in the middle of its build.
        duplicates = [(b if svc is a else a, c, n, d) for svc, c, n, d in uploads[:8]]
        with ThreadPoolExecutor(16) as pool:
            futures = [pool.submit(submit, item) for item in uploads + duplicates]
            _wait_running_stage(a, victim_id)
            job_record = state.get(victim_id)
            assert job_record is not None
            assert job_record.worker is not None
            killed_worker_id = job_record.worker
            killed_pid = int(killed_worker_id.split(":")[1])
            killed = next(p for p in workers if p.pid == killed_pid)
            os.kill(killed_pid, signal.SIGKILL)
            killed.wait(10)
            answers = [f.result() for f in futures]
        assert all(r.status_code in (200, 202) for r in answers), [r.text for r in answers]
        ids = [r.json()["id"] for r in answers[: len(uploads)]]
        assert [r.json()["id"] for r in answers[len(uploads) :]] == ids[:8]
        all_ids = [victim_id, *ids]
        assert len(set(all_ids)) == 40

        deadline = time.monotonic() + 600  # an upper bound, not a speed
        pending = set(all_ids)
        while pending and time.monotonic() < deadline:
            for job_id in list(pending):
                job = state.get(job_id)
                assert job is not None
                assert job.status != "failed", (job, a.logs())
                if job.status == "done":
                    pending.discard(job_id)
            time.sleep(0.2)
        assert not pending, f"{len(pending)} builds not done\n{a.logs()}"

        # every build completed exactly once, never under two leases at once
        for job_id in all_ids:
            assert state.completions(job_id) == 1, job_id
            history = state.history(job_id)
            assert _lease_intervals_disjoint(history), history
            assert [e["ev"] for e in history].count("done") == 1
        victim_history = state.history(victim_id)
        assert [e["ev"] for e in victim_history] == ["claim", "expired", "claim", "done"]
        assert victim_history[0]["worker"] == killed_worker_id
        assert victim_history[2]["worker"] != killed_worker_id
        assert state.get(victim_id).attempts == 2  # type: ignore[union-attr]
        assert state.status_counts() == {
            "queued": 0,
            "running": 0,
            "done": 40,
            "failed": 0,
            "cancelled": 0,
        }

        # the two duplicated-and-done uploads answer 200 with no new work, on either API
        again = b.upload(uploads[0][1], uploads[0][2], depth=uploads[0][3])
        assert again.status_code == 200
        assert again.json()["attempts"] == 1

        # every DAG is served whole by both APIs from the shared store
        sizes: dict[str, int] = {}
        for job_id in all_ids:
            body = a.http.get(f"/dag/{job_id}").content
            assert b.http.get(f"/dag/{job_id}").content == body
            nodes = svdag_format.to_nodes(svdag_format.decode(body))
            assert svdag_format.is_minimal(nodes)
            sizes[job_id] = len(body)
        for job_id in all_ids[:10]:  # second reads from A: cache hits there
            a.http.get(f"/dag/{job_id}")
        assert not list((data / "uploads").iterdir())  # each worker dropped its upload

        # /metrics: shared state identical on both APIs, counters per process
        ma, mb = a.http.get("/metrics"), b.http.get("/metrics")
        assert ma.headers["content-type"].startswith("text/plain")
        for text in (ma.text, mb.text):
            assert _metric(text, "svdag_jobs", 'status="done"') == 40
            assert _metric(text, "svdag_queue_depth") == 0
            assert _metric(text, "svdag_workers") in (2, 3)  # the killed one until it is stale
            count = _metric(text, "svdag_build_duration_seconds_count", 'outcome="done"')
            assert count == 40  # the killed worker's build ended with it, unrecorded
            inf = _metric(text, "svdag_build_duration_seconds_bucket", 'le="+Inf",outcome="done"')
            assert inf == 40
        total = sum(sizes.values())
        top10 = sum(sizes[i] for i in all_ids[:10])
        assert _metric(ma.text, "svdag_served_bytes_total") == total + top10
        assert _metric(mb.text, "svdag_served_bytes_total") == total
        assert _metric(ma.text, "svdag_dag_cache_misses_total") == 40
        assert _metric(ma.text, "svdag_dag_cache_hits_total") == 10
        assert _metric(mb.text, "svdag_dag_cache_hits_total") == 0
    finally:
        a.close()
        b.close()


def test_redis_down_answers_503(tmp_path: Path, redis_server: str) -> None:
    from tests.live_service import free_port

    svc = RedisService(tmp_path / "data", f"redis://127.0.0.1:{free_port()}/0")
    try:
        svc.start_api()
        r = svc.upload(mesh_bytes("suzanne.obj"), "s.obj", depth=4)
        assert r.status_code == 503, r.text
        assert r.headers["content-type"] == "application/problem+json"
        ready = svc.http.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["checks"]["queue"].startswith("failed")
        assert svc.http.get("/metrics").status_code == 503
    finally:
        svc.close()


def test_api_processes_behind_one_port_sum_their_counters(tmp_path: Path, redis_url: str) -> None:
    prom = tmp_path / "prom"
    prom.mkdir()
    svc = RedisService(tmp_path / "data", redis_url, {"PROMETHEUS_MULTIPROC_DIR": str(prom)})
    api = svc._spawn(
        "api", "serve", "--workers", "0", "--api-processes", "2", "--port", str(svc.port)
    )
    try:
        svc.start_worker()
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if svc.http.get("/healthz").status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        job_id = svc.upload(variant("suzanne.obj", "multiproc"), "s.obj", depth=5).json()["id"]
        assert svc.wait_job(job_id)["status"] == "done"
        size, served = 0, 0
        deadline = time.monotonic() + 300
        # A new connection each time, until both processes have served some: which one
        # accepts a connection is the kernel's choice (a busy machine may hand a few
        # dozen in a row to one), so the count is not fixed.
        while served < 24 or len(list(prom.glob("counter_*.db"))) < 2:
            assert time.monotonic() < deadline, f"one API process took all {served} connections"
            with httpx.Client(base_url=svc.url, timeout=30) as http:
                size = len(http.get(f"/dag/{job_id}").content)
            served += 1
            if served >= 24:
                time.sleep(0.05)
        assert len(list(prom.glob("counter_*.db"))) == 2  # both uvicorn processes counted
        for _ in range(4):  # whichever process answers, it sums both
            with httpx.Client(base_url=svc.url, timeout=30) as http:
                text = http.get("/metrics").text
            assert _metric(text, "svdag_served_bytes_total") == served * size
            assert _metric(text, "svdag_jobs", 'status="done"') == 1
    finally:
        api.send_signal(signal.SIGTERM)
        api.wait(20)
        svc.close()
