"""``GET /jobs/{id}``: a build job's status and progress; ``DELETE /jobs/{id}``: cancel it."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool

from svdag_service.api.auth import Builder, Reader
from svdag_service.api.deps import ServicesDep
from svdag_service.api.fields import echo
from svdag_service.api.models import JobOut
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.operations import removal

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
            f"no job with id {echo(job_id, 80)}; ids come from POST /build "
            "(a DAG evicted from the store forgets its job: upload the mesh again)",
        )
    return JobOut.of(job)


@router.delete(
    "/jobs/{job_id}",
    response_model=JobOut,
    summary="Cancel a queued or running build job",
    description="A queued job will not be built; a running build is stopped within about a "
    "second. The job ends `cancelled`; uploading the mesh again builds it anew. Only the "
    "key that submitted the job (or an admin) may cancel it.",
    responses=problem_responses(
        403,
        404,
        409,
        e403="The key does not own this job",
        e404="No job with this id",
        e409="The job has ended already (done, failed or cancelled)",
    ),
)
async def cancel_job(job_id: str, services: ServicesDep, caller: Builder) -> JobOut:
    job = await run_in_threadpool(
        removal.cancel_job, services, job_id, caller.owner, caller.is_admin
    )
    return JobOut.of(job)
