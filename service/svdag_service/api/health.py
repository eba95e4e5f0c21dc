"""``GET /healthz`` (the process answers) and ``GET /readyz`` (it can do its work)."""

from __future__ import annotations

import time
import uuid

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from svdag_service.api.deps import Services, ServicesDep
from svdag_service.api.models import Health, Readiness
from svdag_service.api.problems import PROBLEM_TYPE, problem_responses
from svdag_service.settings import Settings
from svdag_service.storage.disk import free_bytes

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the API answers")
async def healthz() -> Health:
    return Health(status="ok")


def _store_check(settings: Settings) -> tuple[str, str | None]:
    """The store's line of ``checks`` and, when it fails, why (no paths: the body is public)."""
    probe = settings.tmp_dir / f"ready-{uuid.uuid4().hex}"
    try:
        try:
            probe.write_bytes(b"ok")
        finally:
            probe.unlink(missing_ok=True)
        free = free_bytes(settings.dags_dir)
    except OSError as exc:
        return f"failed: {exc.strerror}", f"the data directory is not writable ({exc.strerror})"
    if free < settings.min_free_bytes:
        why = f"{free // 2**20} MiB free, below SVDAG_MIN_FREE_BYTES"
        return f"failed: {why}", f"the data directory is nearly full ({why})"
    return f"ok ({free // 2**20} MiB free)", None


def _checks(services: Services) -> tuple[dict[str, str], list[str]]:
    checks: dict[str, str] = {}
    failed: list[str] = []
    try:
        services.state.ping()
        checks["queue"] = f"ok ({services.queue.size()} messages waiting)"
    except Exception as exc:
        checks["queue"] = f"failed: {exc}"
        failed.append(f"the queue or job state cannot be read ({exc})")
    store_check, store_failure = _store_check(services.settings)
    checks["store"] = store_check
    if store_failure:
        failed.append(store_failure)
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
