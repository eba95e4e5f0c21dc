"""Submitting a build: its content address, what already exists under it, the upload
kept for the worker, the job recorded and queued, and its owner recorded."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from svdag_service import BUILDER_VERSION
from svdag_service.access.keys import ApiKey
from svdag_service.jobs.models import Job, JobStatus
from svdag_service.jobs.state import JobState
from svdag_service.operations.backend import Backend
from svdag_service.operations.errors import QuotaExceeded, TooManyJobs


def canonical_options(
    depth: int,
    bounds: list[float] | None,
    file_type: str,
    extra: Mapping[str, Any] | None = None,
) -> str:
    """The options as canonical JSON (sorted keys, floats as repr).

    ``extra`` holds the options beyond depth, bounds and type that differ from their
    defaults (``colors``, ``color_error``, ...): a build that uses none of them keeps the
    content address it had before they existed.
    """
    options: dict[str, Any] = {"bounds": bounds, "depth": depth, "type": file_type}
    for key, value in (extra or {}).items():
        if key in options:
            raise ValueError(f"option {key!r} is not an extra option")
        options[key] = value
    return json.dumps(options, sort_keys=True, separators=(",", ":"))


def build_id(mesh_sha256: str, options_json: str) -> str:
    """The content address: sha256 of builder version, canonical options and mesh hash."""
    text = f"{BUILDER_VERSION}\n{options_json}\n{mesh_sha256}"
    return hashlib.sha256(text.encode()).hexdigest()


def check_key_limits(state: JobState, key: ApiKey) -> None:
    """Refuse a new build of ``key`` over its ``max_jobs`` or ``max_stored_bytes``.

    Raises:
        TooManyJobs: it has ``max_jobs`` jobs queued or running.
        QuotaExceeded: its stored DAGs hold ``max_stored_bytes`` or more.
    """
    if key.max_jobs is not None:
        active = state.active_jobs(key.name)
        if active >= key.max_jobs:
            raise TooManyJobs(
                f"the API key {key.name!r} has {active} jobs queued or running, its most "
                f"at once; retry when one has ended (or cancel one: DELETE /jobs/{{id}})"
            )
    if key.max_stored_bytes is not None:
        owned = state.stored_bytes(key.name)
        if owned >= key.max_stored_bytes:
            raise QuotaExceeded(
                f"the API key {key.name!r} owns {owned} bytes of stored DAGs, its quota is "
                f"{key.max_stored_bytes}; remove some (DELETE /dag/{{id}}) to build more"
            )


@dataclass(frozen=True)
class Submitted:
    """The job a submission answers with; ``built``: its DAG is stored already."""

    job: Job
    built: bool


def submit(backend: Backend, upload: Path, job: Job, owner: str | None) -> Submitted:
    """Record ``job`` (a new ``queued`` one) unless its id exists, and its owner.

    The upload (a file on the data directory's file system) moves to
    ``uploads/{id}`` when the job is to be built, and is removed otherwise; an upload
    whose job could not be recorded is removed too.

    Raises:
        OSError: the upload could not be kept; one of ``STATE_ERRORS``: the job state.
    """
    submitted = _record(backend, upload, job)
    if owner is not None:
        backend.state.add_owner(submitted.job.id, owner)
    return submitted


def _record(backend: Backend, upload: Path, job: Job) -> Submitted:
    state, store = backend.state, backend.store
    existing = state.get(job.id)
    if existing is not None and existing.status.active:
        upload.unlink(missing_ok=True)
        return Submitted(existing, built=False)
    if existing is not None and existing.status == JobStatus.DONE and store.has(job.id):
        upload.unlink(missing_ok=True)
        return Submitted(existing, built=True)
    dest = _keep(upload, backend.settings.uploads_dir / job.id)
    try:
        if existing is not None:
            if not state.resubmit(job.id, existing.status):
                return Submitted(state.get(job.id) or existing, built=False)
        else:
            stored, created = state.create(job)
            if not created:
                return Submitted(stored, built=stored.status == JobStatus.DONE)
    except BaseException:
        dest.unlink(missing_ok=True)  # no job points at it
        raise
    backend.queue.enqueue(job.id)  # if this is lost, a worker re-sends it (stale_queued)
    return Submitted(state.get(job.id) or job, built=False)


def _keep(upload: Path, dest: Path) -> Path:
    """Move the received mesh, fsynced, to ``dest``."""
    with open(upload, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(upload, dest)
    return dest
