"""``GET /metrics``: Prometheus text format (see :mod:`svdag_service.metrics`)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.concurrency import run_in_threadpool

from svdag_service.api.deps import ServicesDep
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.jobs.state import STATE_ERRORS
from svdag_service.metrics import CONTENT_TYPE

router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    summary="Prometheus metrics: queue depth, jobs by status, build durations, cache, bytes",
    response_class=Response,
    responses={
        200: {"content": {CONTENT_TYPE: {"schema": {"type": "string"}}}},
        **problem_responses(503, e503="The job state cannot be read"),
    },
)
async def get_metrics(services: ServicesDep) -> Response:
    try:
        body = await run_in_threadpool(services.metrics.render)
    except STATE_ERRORS as exc:
        raise Problem(503, f"the job state cannot be read for the metrics: {exc}") from None
    return Response(body, media_type=CONTENT_TYPE)
