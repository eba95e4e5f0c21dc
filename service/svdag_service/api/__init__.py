"""The HTTP API: :func:`create_app` builds the FastAPI application from settings.

Routers, one per resource: ``builds`` (``POST /build``), ``jobs``, ``dags``
(``/dag/{id}``, ``/dag/{id}/stats``, ``/dags``), ``rays`` (``POST /dag/{id}/rays``,
``GET /dag/{id}/render.png``), ``views`` (``GET /dag/{id}/camera``), ``health``,
``metrics``, ``docs``, ``pages`` (``/``, ``/view/{id}``: :mod:`svdag_service.web`); the
routes stay thin: what is not HTTP lives in :mod:`svdag_service.operations` and below.

May import: operations, metrics and every package below them; only :mod:`.cli` imports
it (``make lint``'s contracts).
"""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
from fastapi import FastAPI

from svdag import __version__
from svdag_service.access.keys import KeyFile, KeyFileError
from svdag_service.access.ratelimit import RateLimiter
from svdag_service.api import (
    builds,
    dags,
    docs,
    exports,
    health,
    jobs,
    metrics,
    pages,
    rays,
    views,
)
from svdag_service.api.auth import docs_dependencies
from svdag_service.api.deps import Services
from svdag_service.api.openapi import document
from svdag_service.api.problems import install_problem_handlers
from svdag_service.jobs.factory import open_job_state
from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.metrics import ApiMetrics
from svdag_service.settings import Settings
from svdag_service.storage.disk import stale_scratch_seconds, sweep
from svdag_service.storage.store import DagCache, DagStore
from svdag_service.tracer.tracer import Tracer


def create_services(settings: Settings) -> Services:
    """Open the job state, queue and store named by ``settings``."""
    settings.prepare()
    sweep(settings.tmp_dir, stale_scratch_seconds(settings.body_max_seconds))
    store = DagStore(settings.dags_dir, settings.tmp_dir, settings.store_max_bytes)
    state = open_job_state(settings)
    queue = JobQueue(settings)
    # prometheus-client's own switch, read when it is imported (svdag serve sets it).
    multiproc = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    api_metrics = ApiMetrics(
        state,
        queue,
        live_seconds=max(3 * settings.lease_seconds, 10.0),
        multiprocess_dir=Path(multiproc) if multiproc else None,
    )
    return Services(
        settings=settings,
        state=state,
        queue=queue,
        store=store,
        cache=DagCache(
            store,
            settings.cache_entries,
            settings.store_touch_seconds,
            on_lookup=api_metrics.cache_lookup,
        ),
        check_limiter=anyio.CapacityLimiter(2),
        metrics=api_metrics,
        tracer=Tracer(settings.trace_threads, platform=settings.opencl_platform),
        keys=KeyFile(settings.keys_path),
        rates={
            "build": RateLimiter(settings.rate_build),
            "rays": RateLimiter(settings.rate_rays),
            "render": RateLimiter(settings.rate_render),
        },
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API application on ``settings`` (default: from the ``SVDAG_*`` environment)."""
    settings = settings or Settings()
    services = create_services(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        services.tracer.clear()
        services.cache.close()

    app = FastAPI(
        title="svdag",
        version=__version__,
        summary="Triangle meshes to sparse voxel DAGs (Kämpe et al. 2013)",
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.services = services
    install_problem_handlers(app)
    for module in (builds, jobs, dags, rays, views, health, pages):
        app.include_router(module.router)
    app.include_router(exports.router)
    app.include_router(docs.assets_router)
    guard = docs_dependencies(settings.public_docs)
    app.include_router(metrics.router, dependencies=guard)
    app.include_router(docs.router, dependencies=guard)
    app.state.openapi_documents = {}

    def openapi() -> dict[str, Any]:
        try:
            keys_required = services.keys.configured()
        except KeyFileError:
            keys_required = True
        return document(app, settings, keys_required)

    app.openapi = openapi  # type: ignore[method-assign]
    return app
