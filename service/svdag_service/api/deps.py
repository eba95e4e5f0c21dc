"""The API's services and the dependencies that hand them to routes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import anyio
from fastapi import Depends, Request

from svdag_service.access.keys import KeyFile
from svdag_service.access.ratelimit import RateLimiter
from svdag_service.jobs.huey_queue import JobQueue
from svdag_service.jobs.state import JobState
from svdag_service.metrics import ApiMetrics
from svdag_service.settings import Settings
from svdag_service.storage.store import DagCache, DagStore
from svdag_service.tracer.tracer import Tracer


@dataclass
class Services:
    """What one API process holds: settings, job state, queue, store, its cache, metrics,
    its tracer (OpenCL device handles, tracing threads), the API keys and the request
    rates per endpoint group (``build``, ``rays``, ``render``)."""

    settings: Settings
    state: JobState
    queue: JobQueue
    store: DagStore
    cache: DagCache
    check_limiter: anyio.CapacityLimiter
    metrics: ApiMetrics
    tracer: Tracer
    keys: KeyFile
    rates: dict[str, RateLimiter]


def get_services(request: Request) -> Services:
    services: Services = request.app.state.services
    return services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_tracer(request: Request) -> Tracer:
    """This process's :class:`Tracer`."""
    tracer: Tracer = request.app.state.services.tracer
    return tracer


TracerDep = Annotated[Tracer, Depends(get_tracer)]
