"""``GET /jobs/{id}``: a build job's status and progress."""

from __future__ import annotations

from fastapi import APIRouter

from svdag_service.api.auth import Reader
from svdag_service.api.deps import ServicesDep
from svdag_service.api.models import JobOut
from svdag_service.api.problems import Problem, problem_responses

router = APIRouter(tags=["jobs"])


@router.get(
    "/jobs/{job_id}",
    response_model=JobOut,
    summary="A build job's status",
    responses=problem_responses(404, e404="No job with this id"),
)
def get_job(job_id: str, services: ServicesDep, caller: Reader) -> JobOut:
    job = services.state.get(job_id)
    if job is None:
        raise Problem(
            404,
            f"no job with id {job_id!r}; ids come from POST /build "
            "(a DAG evicted from the store forgets its job: upload the mesh again)",
        )
    return JobOut.of(job)
