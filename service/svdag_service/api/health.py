"""``GET /healthz`` (the process answers) and ``GET /readyz`` (it can do its work)."""

from __future__ import annotations

import os
import time
import uuid

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from svdag_service.api.deps import Services, ServicesDep
from svdag_service.api.models import Health, Readiness
from svdag_service.api.problems import PROBLEM_TYPE, problem_responses

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the API answers")
async def healthz() -> Health:
    return Health(status="ok")


def _checks(services: Services) -> tuple[dict[str, str], list[str]]:
    checks: dict[str, str] = {}
    failed: list[str] = []
    try:
        services.state.ping()
        checks["queue"] = f"ok ({services.queue.size()} messages waiting)"
    except Exception as exc:
        checks["queue"] = f"failed: {exc}"
        failed.append(f"the queue or job state cannot be read ({exc})")
    probe = services.settings.tmp_dir / f"ready-{uuid.uuid4().hex}"
    try:
        probe.write_bytes(b"ok")
        probe.unlink()
        st = os.statvfs(services.settings.dags_dir)
        checks["store"] = f"ok ({st.f_bavail * st.f_frsize // 2**20} MiB free)"
    except OSError as exc:
        checks["store"] = f"failed: {exc}"
        failed.append(f"the store at {services.settings.data} is not writable ({exc})")
    stale = max(3 * services.settings.lease_seconds, 10.0)
    state_ok = checks["queue"].startswith("ok")
    workers = services.state.live_workers(time.time() - stale) if state_ok else []
    devices = sorted({w.device for w in workers if w.device})
    if devices:
        checks["opencl"] = f"ok ({len(workers)} workers; {', '.join(devices)})"
    else:
        checks["opencl"] = "failed: no worker with an OpenCL device"
        failed.append(
            f"no worker with a usable OpenCL device has checked in within {stale:.0f} s; "
            "start one with `svdag worker` (or `svdag serve --workers 1`)"
        )
    return checks, failed


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness: queue, store and an OpenCL device (a live worker) usable",
    responses=problem_responses(503, e503="Not ready: the body's `checks` say what fails"),
)
async def readyz(services: ServicesDep) -> JSONResponse:
    checks, failed = await run_in_threadpool(_checks, services)
    if failed:
        body = {
            "type": "about:blank",
            "title": "Service Unavailable",
            "status": 503,
            "detail": "not ready: " + "; ".join(failed),
            "checks": checks,
        }
        return JSONResponse(body, status_code=503, media_type=PROBLEM_TYPE)
    return JSONResponse({"status": "ready", "checks": checks})
