"""Cancelling a job and removing a stored DAG, by their owner or an admin."""

from __future__ import annotations

from svdag_service.jobs.models import Cancellation, Job
from svdag_service.operations.backend import Backend
from svdag_service.operations.errors import Conflict, NotAllowed, NotFound


def _owned_job(backend: Backend, job_id: str, owner: str | None, is_admin: bool) -> Job:
    job = backend.state.get(job_id)
    if job is None:
        raise NotFound(f"no job with id {job_id[:80]!r}")
    if not is_admin and owner not in backend.state.owners(job_id):
        raise NotAllowed("only the job's owner (the key that submitted it) or an admin may")
    return job


def cancel_job(backend: Backend, job_id: str, owner: str | None, is_admin: bool) -> Job:
    """Cancel a queued or running job; a running build stops at its next heartbeat (within
    a second) and its upload is removed.

    Raises:
        NotFound, NotAllowed; Conflict: the job has ended already.
    """
    _owned_job(backend, job_id, owner, is_admin)
    result: Cancellation | None = backend.state.cancel(job_id)
    if result is None:
        raise NotFound(f"no job with id {job_id[:80]!r}")
    if not result.changed:
        raise Conflict(
            f"the job is {result.previous} already; only queued or running jobs can be "
            "cancelled (DELETE /dag/{id} removes a built DAG)"
        )
    (backend.settings.uploads_dir / job_id).unlink(missing_ok=True)
    return result.job


def delete_dag(backend: Backend, dag_id: str, owner: str | None, is_admin: bool) -> bool:
    """Remove a stored DAG for the caller: an admin removes it; an owner gives up their
    ownership, and the DAG goes with its last owner. Returns whether it left the store.

    Raises:
        NotFound: no such DAG stored; NotAllowed; Conflict: it is being served right now.
    """
    state, store = backend.state, backend.store
    if not store.has(dag_id):
        raise NotFound(f"no stored DAG with id {dag_id[:80]!r}")
    owners = state.owners(dag_id)
    if not is_admin and owner not in owners:
        raise NotAllowed("only the DAG's owners (the keys that built it) or an admin may")
    if not is_admin and owners - {str(owner)}:
        state.remove_owner(dag_id, str(owner))
        return False  # the other owners keep it
    if not store.remove(dag_id):
        if store.has(dag_id):
            raise Conflict("the DAG is being downloaded or traced right now; try again shortly")
        raise NotFound(f"no stored DAG with id {dag_id[:80]!r}")
    state.delete(dag_id)
    return True
