"""The job's estimated time left, from its progress so far."""

from __future__ import annotations

import pytest

from svdag_service.api.models import eta_seconds
from svdag_service.jobs.models import Job, JobStatus


def test_eta_extrapolates_the_time_so_far() -> None:
    job = Job(
        id="x", status=JobStatus.RUNNING, options={"depth": 10}, progress=0.25, started_at=100.0
    )
    assert eta_seconds(job, now=110.0) == pytest.approx(30.0)


@pytest.mark.parametrize(
    ("status", "progress", "started"),
    [("queued", 0.0, None), ("running", 0.0, 100.0), ("done", 1.0, 100.0), ("failed", 0.5, 100.0)],
)
def test_no_eta_unless_running_with_progress(
    status: str, progress: float, started: float | None
) -> None:
    job = Job(id="x", status=status, options={}, progress=progress, started_at=started)  # type: ignore[arg-type]
    assert eta_seconds(job, now=120.0) is None
