"""The JSON bodies of the API (response models; times are ISO 8601 UTC)."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from svdag_service.jobs.models import Job, JobStatus


def iso(t: float | None) -> datetime | None:
    """Epoch seconds as an aware UTC datetime."""
    return None if t is None else datetime.fromtimestamp(t, UTC)


def eta_seconds(job: Job, now: float | None = None) -> float | None:
    """Seconds a running build has left, extrapolated from its progress so far."""
    if job.status != "running" or job.started_at is None or job.progress < 0.02:
        return None
    elapsed = (time.time() if now is None else now) - job.started_at
    return max(0.0, elapsed * (1.0 - job.progress) / job.progress)


class JobLinks(BaseModel):
    job: str = Field(description="this job")
    dag: str = Field(description="the .svdag file (once done)")
    stats: str = Field(description="the build statistics (once done)")


class BuildOptionsOut(BaseModel):
    depth: int = Field(description="the grid is 2^depth voxels on a side")
    bounds: list[float] | None = Field(
        description="x, y, z of the grid's min corner and its side, mesh units; null: fitted"
    )
    type: str = Field(description="mesh file type")
    colors: bool = Field(default=False, description="the mesh's colours are kept")
    color_error: int = Field(
        default=0, ge=0, le=255, description="per-channel error bound of the stored colours"
    )
    encoding: Literal["svdag", "ssvdag"] = Field(
        default="svdag",
        description="the file's payload: svdag (plain DAG) or ssvdag (minimal under mirrors)",
    )


class JobOut(BaseModel):
    """A build job."""

    id: str = Field(description="build id: sha256 of builder version, options and mesh bytes")
    status: JobStatus
    progress: float = Field(ge=0, le=1, description="fraction of the build done")
    stage: str = Field(description="what the build is doing (queued, load, voxelize, ...)")
    eta_seconds: float | None = Field(
        default=None,
        description="estimated seconds left, from the time taken so far; null unless running",
    )
    error: str | None = Field(description="why the job failed; null unless failed")
    created_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int = Field(description="workers that started this job")
    options: BuildOptionsOut
    filename: str | None = Field(description="name of the uploaded file")
    mesh_bytes: int = Field(description="size of the uploaded mesh")
    dag_bytes: int | None = Field(description="size of the .svdag file once done")
    links: JobLinks

    @classmethod
    def of(cls, job: Job) -> JobOut:
        return cls(
            id=job.id,
            status=job.status,
            progress=max(0.0, min(1.0, job.progress)),
            stage=job.stage,
            eta_seconds=eta_seconds(job),
            error=job.error,
            created_at=iso(job.created_at),
            started_at=iso(job.started_at),
            finished_at=iso(job.finished_at),
            attempts=job.attempts,
            options=BuildOptionsOut(
                depth=int(job.options["depth"]),
                bounds=job.options.get("bounds"),
                type=str(job.options.get("type", "")),
                colors=bool(job.options.get("colors", False)),
                color_error=int(job.options.get("color_error", 0)),
                encoding="ssvdag" if job.options.get("encoding") == "ssvdag" else "svdag",
            ),
            filename=job.filename,
            mesh_bytes=job.mesh_bytes,
            dag_bytes=job.dag_bytes,
            links=JobLinks(
                job=f"/jobs/{job.id}", dag=f"/dag/{job.id}", stats=f"/dag/{job.id}/stats"
            ),
        )


class DagStatsOut(BaseModel):
    """The statistics of a stored DAG, with its job's times."""

    id: str
    size: int = Field(description="bytes of the .svdag file")
    etag: str
    options: dict[str, Any]
    stats: dict[str, Any] = Field(
        description="depth, resolution, triangles, voxels, levels, svo/dag nodes and bytes, "
        "reduction, bits_per_voxel, encoding (svdag or ssvdag), timings (s), peak_rss_bytes, "
        "device; an ssvdag build adds svdag_nodes, svdag_bytes (the plain DAG's) and "
        "symmetry_ratio (dag_bytes / svdag_bytes), levels[].svdag_nodes, and its dag_nodes "
        "and dag_bytes are the stored (mirror-minimal) DAG's; a colour build adds "
        "colors (count, bytes, bits_per_voxel, max_error, encode_seconds, sample_seconds) "
        "and warnings"
    )
    created_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None


class DagItem(BaseModel):
    id: str
    size: int | None
    etag: str | None
    options: dict[str, Any]
    filename: str | None
    created_at: datetime | None
    finished_at: datetime | None
    links: JobLinks


class DagList(BaseModel):
    """A page of stored DAGs, newest first."""

    items: list[DagItem]
    next_cursor: str | None = Field(description="pass as `cursor` for the next page; null: last")


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    status: Literal["ready"]
    checks: dict[str, str]
