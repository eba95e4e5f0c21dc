"""Killed workers, restarted APIs, time limits, crashed builds."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from svdag import format as svdag_format
from svdag_service.worker.constants import heartbeat_seconds, maintenance_seconds
from svdag_service.worker.messages import BuildRequest
from svdag_service.worker.process import Builder
from tests.live_service import Service

from .conftest import builder_of, mesh_bytes, variant


def test_sigkill_worker_mid_build_then_done(fresh_service: Service) -> None:
    svc = fresh_service
    worker = svc.start_worker()
    builder = builder_of(worker.pid)
    r = svc.upload(variant("stanford_bunny.obj", "kill"), "bunny.obj", depth=12)
    job_id = r.json()["id"]
    running = svc.wait_running(job_id)
    assert running["attempts"] == 1
    os.kill(worker.pid, signal.SIGKILL)
    worker.wait(10)
    time.sleep(0.5)
    stat = Path(f"/proc/{builder}/stat")  # the builder child dies with its worker
    assert not stat.exists() or stat.read_text().split()[2] == "Z"
    assert svc.http.get(f"/jobs/{job_id}").json()["status"] == "running"
    svc.start_worker()
    done = svc.wait_job(job_id, timeout=120)
    assert done["status"] == "done", done
    assert done["attempts"] == 2
    svdag_format.to_nodes(svdag_format.decode(svc.http.get(f"/dag/{job_id}").content))


def test_api_restart_with_jobs_queued(fresh_service: Service) -> None:
    svc = fresh_service
    ids = []
    for i in range(3):
        r = svc.upload(variant("suzanne.obj", f"restart{i}"), "s.obj", depth=5)
        assert r.status_code == 202
        ids.append(r.json()["id"])
    r = svc.http.get(f"/dag/{ids[0]}")
    assert r.status_code == 409
    assert r.json()["job_status"] == "queued"
    assert svc.http.get("/readyz").status_code == 503  # no worker: no OpenCL device
    svc.stop_api()
    svc.start_api()
    for job_id in ids:
        assert svc.http.get(f"/jobs/{job_id}").json()["status"] == "queued"
    svc.start_worker()
    for job_id in ids:
        assert svc.wait_job(job_id)["status"] == "done"
    # and a worker restarted with a job queued picks it up too
    svc.stop_workers()
    r = svc.upload(variant("suzanne.obj", "after-workers"), "s.obj", depth=5)
    svc.start_worker()
    assert svc.wait_job(r.json()["id"])["status"] == "done"


# A lease far shorter than any builder start-up (spawn, OpenCL programs, a warm-up
# build): a worker that started its child while holding a lease would lose the job.
SHORT_LEASE = "0.5"


def test_time_limit_fails_job_and_pool_recovers(tmp_path: Path) -> None:
    svc = Service(
        tmp_path / "data",
        {"SVDAG_JOB_TIMEOUT": "1", "SVDAG_MAX_DEPTH": "16", "SVDAG_LEASE_SECONDS": SHORT_LEASE},
    )
    try:
        svc.start_api()
        svc.start_worker()
        # depth 16: minutes of build (hundreds of times the 1 s limit) on any machine
        slow = svc.upload(variant("stanford_bunny.obj", "slow"), "b.obj", depth=16).json()["id"]
        quick = svc.upload(mesh_bytes("suzanne.obj"), "s.obj", depth=5).json()["id"]
        failed = svc.wait_job(slow)
        assert failed["status"] == "failed"
        assert "time limit" in failed["error"]
        assert "SVDAG_JOB_TIMEOUT" in failed["error"]
        done = svc.wait_job(quick)
        assert done["status"] == "done", done
        assert done["attempts"] == 1
        assert svc.http.get(f"/dag/{slow}").status_code == 422
    finally:
        svc.close()


def test_builder_dead_while_idle_is_restarted_before_the_next_claim(tmp_path: Path) -> None:
    svc = Service(tmp_path / "data", {"SVDAG_LEASE_SECONDS": SHORT_LEASE})
    try:
        svc.start_api()
        worker = svc.start_worker()
        old = builder_of(worker.pid)
        os.kill(old, signal.SIGKILL)  # idle: no job holds a lease
        job_id = svc.upload(mesh_bytes("suzanne.obj"), "s.obj", depth=5).json()["id"]
        done = svc.wait_job(job_id)
        assert done["status"] == "done", done
        assert done["attempts"] == 1  # the lease was never lost to the start-up
        assert builder_of(worker.pid) != old
    finally:
        svc.close()


def test_crashed_build_fails_with_message_and_pool_recovers(fresh_service: Service) -> None:
    svc = fresh_service
    worker = svc.start_worker()
    r = svc.upload(variant("stanford_bunny.obj", "crash"), "b.obj", depth=12)
    job_id = r.json()["id"]
    svc.wait_running(job_id)
    # SIGKILL, as the kernel's OOM killer sends it (PoCL's LLVM catches a sent SIGSEGV).
    os.kill(builder_of(worker.pid), signal.SIGKILL)
    failed = svc.wait_job(job_id)
    assert failed["status"] == "failed"
    assert "crashed" in failed["error"], failed
    assert "SIGKILL" in failed["error"], failed
    assert worker.poll() is None  # the worker itself lives on
    after = svc.upload(mesh_bytes("suzanne.obj"), "s.obj", depth=5).json()["id"]
    done = svc.wait_job(after)
    assert done["status"] == "done", done
    assert done["attempts"] == 1
    # uploading the failed mesh again builds it again (a crash may not repeat)
    again = svc.upload(variant("stanford_bunny.obj", "crash"), "b.obj", depth=12)
    assert again.status_code == 202
    assert again.json()["id"] == job_id


def test_heartbeat_interval_is_at_most_a_second() -> None:
    assert heartbeat_seconds(30.0) == 1.0  # the default lease: one renewal a second
    assert heartbeat_seconds(0.5) == 0.125  # a quarter of a short lease
    assert heartbeat_seconds(0.01) == 0.05
    assert maintenance_seconds(30.0) == 5.0  # the maintenance thread keeps its pace


def test_refused_heartbeat_stops_the_build_within_a_second(tmp_path: Path) -> None:
    """A job cancelled (or its lease lost) mid-build: the heartbeat refuses at the next
    tick, a worker's tick at the default lease, and the build is killed there."""
    mesh = tmp_path / "bunny.obj"
    mesh.write_bytes(variant("stanford_bunny.obj", "refused"))
    tick_seconds = heartbeat_seconds(30.0)
    cancelled_at: list[float] = []

    def tick(stage: str, progress: float) -> bool:
        now = time.monotonic()
        if not cancelled_at and stage == "voxelize":
            cancelled_at.append(now + 0.01)  # cancelled just after this renewal
        return not (cancelled_at and now >= cancelled_at[0])

    builder = Builder(startup_timeout=600)
    try:
        assert builder.start()
        # depth 13: several seconds of build, so that it is cancelled while it runs
        outcome = builder.run(BuildRequest(str(mesh), depth=13), 600, tick, tick_seconds)
        stopped = time.monotonic()
        assert outcome.kind == "lost", outcome
        assert stopped - cancelled_at[0] < tick_seconds + 0.5
        assert not builder.alive()
    finally:
        builder.stop()


def test_sigterm_worker_gives_its_job_back(fresh_service: Service) -> None:
    svc = fresh_service
    worker = svc.start_worker()
    job_id = svc.upload(variant("stanford_bunny.obj", "term"), "b.obj", depth=12).json()["id"]
    svc.wait_running(job_id)
    worker.send_signal(signal.SIGTERM)  # a graceful stop (svdag serve's, a container's)
    worker.wait(60)
    job = svc.http.get(f"/jobs/{job_id}").json()
    assert job["status"] == "queued", job  # given back, not failed
    assert (svc.data / "uploads" / job_id).is_file()
    svc.start_worker()
    done = svc.wait_job(job_id)
    assert done["status"] == "done", done
