"""Why a DAG is not in the store, said as a problem (the job state tells)."""

from __future__ import annotations

from svdag_service.api.deps import Services
from svdag_service.api.fields import echo
from svdag_service.api.problems import Problem
from svdag_service.jobs.models import JobStatus
from svdag_service.storage.store import valid_id


def not_stored(services: Services, dag_id: str) -> Problem:
    """The problem that says why ``dag_id`` is not in the store: 404 unknown or evicted,
    409 not built yet, 422 its build failed."""
    job = services.state.get(dag_id) if valid_id(dag_id) else None
    if job is None:
        return Problem(
            404,
            f"no DAG with id {echo(dag_id, 80)}; ids are the 64-hex-digit ids POST /build returns",
        )
    if job.status.active:
        return Problem(
            409,
            f"the DAG is not built yet: job {dag_id} is {job.status} "
            f"({job.stage}, {job.progress:.0%}); poll /jobs/{dag_id}",
            title="Not built yet",
            job_status=job.status,
            progress=job.progress,
            stage=job.stage,
        )
    if job.status == JobStatus.CANCELLED:
        return Problem(
            404,
            f"job {dag_id} was cancelled before its DAG was built; upload the mesh again",
            job_status="cancelled",
        )
    if job.status == JobStatus.FAILED:
        return Problem(
            422,
            f"the build failed: {job.error}",
            title="Build failed",
            job_status="failed",
            error=job.error,
        )
    return Problem(
        404,
        f"DAG {dag_id} is no longer stored (evicted by the store quota); upload the mesh again",
    )
