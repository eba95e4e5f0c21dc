"""The service's settings: one class, read from ``SVDAG_*`` environment variables.

Command-line options of ``svdag serve`` / ``svdag worker`` override the environment;
the resolved settings travel to worker processes as ``SVDAG_*`` variables again
(:meth:`Settings.to_env`). Sizes are in bytes, durations in seconds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Self

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024


class Settings(BaseSettings):
    """Everything the API and the workers can be configured with."""

    model_config = SettingsConfigDict(env_prefix="SVDAG_", extra="ignore", validate_default=True)

    data: Path = Field(
        default=Path("data"), description="data directory: queue, job state, uploads, DAGs"
    )
    host: str = Field(default="127.0.0.1", description="address the API listens on")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port of the API")
    workers: int = Field(default=1, ge=0, description="worker processes `svdag serve` starts")
    api_processes: int = Field(default=1, ge=1, description="uvicorn processes serving the API")
    queue_url: str | None = Field(
        default=None,
        description="job queue and job state: unset or sqlite:///PATH for embedded SQLite "
        "under the data directory (one host); redis://[:password@]host:port/db (or rediss://, "
        "unix://) for a Redis server shared by API processes and workers on many hosts",
    )
    job_timeout: float | None = Field(
        default=None,
        gt=0,
        description="seconds any build may run, whatever its depth; unset: the limit "
        "follows the depth (job_timeout_base, job_timeout_growth)",
    )
    job_timeout_base: float = Field(
        default=1800.0,
        gt=0,
        description="seconds a build of depth up to job_timeout_from_depth may run (a "
        "depth-15 build takes 30-75 s on 2 cores)",
    )
    job_timeout_growth: float = Field(
        default=3.0,
        ge=1,
        description="the limit's factor per depth above job_timeout_from_depth (the work "
        "grows ~4x a depth; defaults: depth 16 1.5 h, 17 4.5 h, where a depth-17 build "
        "took 10-23 minutes on 2 cores)",
    )
    job_timeout_from_depth: int = Field(
        default=15, ge=2, le=21, description="the deepest build held to job_timeout_base"
    )
    lease_seconds: float = Field(
        default=30.0,
        gt=0,
        description="a running job whose worker has not renewed its lease for "
        "this long is given to another worker",
    )
    builder_start_timeout: float = Field(
        default=600.0,
        gt=0,
        description="seconds a worker's builder process may take to start (OpenCL programs "
        "compiled on a cold PoCL cache); not counted in job_timeout",
    )
    max_attempts: int = Field(
        default=3, ge=1, description="builds of one job lost with their worker"
    )
    queue_poll_seconds: float = Field(
        default=0.5, gt=0, description="longest wait between queue polls"
    )
    store_max_bytes: int = Field(default=0, ge=0, description="DAG store quota; 0 for none")
    store_touch_seconds: float = Field(
        default=60.0, ge=0, description="a served DAG's last use is recorded at most this often"
    )
    max_upload_bytes: int = Field(
        default=256 * MIB, gt=0, description="largest accepted mesh upload"
    )
    max_archive_bytes: int = Field(
        default=1024 * MIB, gt=0, description="largest total uncompressed size of a .zip upload"
    )
    max_grid_voxels: int = Field(
        default=32 * MIB,
        ge=1,
        description="most set voxels of a voxel grid upload (.binvox, .vdb, an octree zip); "
        "its side is at most 2^max_depth",
    )
    grid_reader_memory_bytes: int = Field(
        default=4096 * MIB,
        ge=256 * MIB,
        description="address space of the process that reads a .vdb upload for its build "
        "(OpenVDB's module; at upload it has check_upload_memory_bytes)",
    )
    export_max_bytes: int = Field(
        default=2048 * MIB, gt=0, description="largest export GET /dag/{id}/export/{format} serves"
    )
    export_max_dag_bytes: int = Field(
        default=1024 * MIB,
        gt=0,
        description="largest .svdag file exported by the API (the export loads it in the API "
        "process); larger ones: download and run `svdag export`",
    )
    export_max_seconds: float = Field(
        default=600.0, gt=0, description="longest a VDB export by the API may take"
    )
    export_binvox_max_resolution: int = Field(
        default=1024,
        ge=4,
        le=1024,
        description="largest grid side the API exports as binvox (dense; 1024: depth 10, "
        "the most binvox export makes)",
    )
    check_upload_max_bytes: int = Field(
        default=1 * MIB,
        ge=0,
        description="uploads up to this size are parsed at once (422 at upload)",
    )
    check_upload_memory_bytes: int = Field(
        default=2048 * MIB,
        ge=256 * MIB,
        description="address space of the process that parses uploads at once (413 above)",
    )
    check_upload_seconds: float = Field(
        default=30.0, gt=0, description="longest parse of an upload at once (413 above)"
    )
    max_mesh_triangles: int = Field(
        default=50_000_000,
        ge=1,
        description="most triangles a mesh may declare, every instance counted (413 above)",
    )
    min_depth: int = Field(default=2, ge=2, description="smallest accepted depth")
    max_depth: int = Field(default=17, ge=2, le=21, description="largest accepted depth")
    default_depth: int = Field(
        default=10, ge=2, le=21, description="depth of a build that names none"
    )
    cache_entries: int = Field(default=256, ge=1, description="DAGs the API keeps open and mapped")
    test_rays: int = Field(
        default=1_000_000,
        ge=0,
        description="rays traced through every new DAG after its build (0: no test rays)",
    )
    test_ray_sample: int = Field(
        default=10_000,
        ge=0,
        description="of the test rays, how many are checked against the mesh itself",
    )
    max_rays_per_request: int = Field(
        default=1_000_000,
        ge=1,
        description="most rays one POST /dag/{id}/rays may trace (413 above)",
    )
    max_json_rays: int = Field(
        default=10_000,
        ge=1,
        description="most rays of a JSON body to POST /dag/{id}/rays (413 above; "
        "send application/x-npy for more)",
    )
    render_max_size: int = Field(
        default=4096, ge=1, le=4096, description="largest width or height of a render, pixels"
    )
    render_max_ao: int = Field(
        default=64, ge=0, le=256, description="most ambient-occlusion rays per pixel of a render"
    )
    render_max_rays: int = Field(
        default=100_000_000,
        ge=1,
        description="most rays one render may trace: width * height * samples * (1 + shadows + ao)",
    )
    render_max_samples: int = Field(
        default=16, ge=1, le=64, description="most anti-aliasing samples per pixel of a render"
    )
    render_cache_per_dag: int = Field(
        default=32, ge=1, description="cached renders kept per DAG (the oldest go first)"
    )
    trace_threads: int = Field(
        default=2, ge=1, description="rays and render requests an API process traces at once"
    )
    opencl_platform: str = Field(
        default="Portable Computing Language",
        min_length=1,
        description="OpenCL platform the builds and the tracer run on: (a part of) its name, "
        "any case; the first platform with a device when none matches",
    )
    keys_file: Path | None = Field(
        default=None,
        description="API key file (`svdag keys add`); default: keys.json in the data "
        "directory. With no key in it the API is open, which `svdag serve` allows only on "
        "a loopback host",
    )
    public_docs: bool = Field(
        default=True,
        description="/docs, /openapi.json and /metrics answer without a key; false: they "
        "need a key with the read scope",
    )
    rate_build: int = Field(
        default=60,
        ge=0,
        description="POST /build requests a minute per key (or client "
        "address when the API is open); 0: no limit",
    )
    rate_rays: int = Field(
        default=600,
        ge=0,
        description="POST /dag/{id}/rays requests a minute per key or address; 0: no limit",
    )
    rate_render: int = Field(
        default=120,
        ge=0,
        description="GET /dag/{id}/render.png requests a minute per key or address; 0: no limit",
    )
    body_idle_seconds: float = Field(
        default=30.0, gt=0, description="an upload that sends no byte for this long is dropped"
    )
    body_max_seconds: float = Field(
        default=900.0, gt=0, description="an upload that takes longer than this is dropped"
    )
    header_timeout_seconds: float = Field(
        default=10.0,
        gt=0,
        description="a connection that has not sent a request's "
        "headers this long after it opened (or after its last answer) is closed",
    )
    max_connections: int = Field(
        default=256,
        ge=1,
        description="connections and requests an API process serves at once (503 above)",
    )
    min_free_bytes: int = Field(
        default=256 * MIB,
        ge=0,
        description="below this much free space in the data "
        "directory POST /build answers 507 and /readyz is not ready",
    )
    log_level: str = Field(default="info", description="uvicorn / worker log level")

    @model_validator(mode="after")
    def _check(self) -> Self:
        schemes = ("sqlite:///", "redis://", "rediss://", "unix://")
        if self.queue_url and not self.queue_url.startswith(schemes):
            raise ValueError(
                f"queue_url {self.queue_url!r} is neither sqlite:///PATH nor a Redis URL "
                "(redis://host:6379/0, rediss://, unix://); leave it unset for SQLite "
                "under the data directory"
            )
        if self.min_depth > self.max_depth:
            raise ValueError(
                f"min_depth ({self.min_depth}) is larger than max_depth ({self.max_depth})"
            )
        if not self.min_depth <= self.default_depth <= self.max_depth:
            raise ValueError(
                f"default_depth ({self.default_depth}) is outside "
                f"{self.min_depth}..{self.max_depth}"
            )
        return self

    def job_time_limit(self, depth: int) -> tuple[float, str]:
        """Seconds a build of ``depth`` may run, and where that limit comes from."""
        if self.job_timeout is not None:
            return self.job_timeout, "SVDAG_JOB_TIMEOUT"
        above = max(0, depth - self.job_timeout_from_depth)
        limit = self.job_timeout_base * self.job_timeout_growth**above
        if above == 0:
            return limit, f"SVDAG_JOB_TIMEOUT_BASE, for depths up to {self.job_timeout_from_depth}"
        return limit, (
            f"depth {depth}: SVDAG_JOB_TIMEOUT_BASE {self.job_timeout_base:g} s x "
            f"SVDAG_JOB_TIMEOUT_GROWTH {self.job_timeout_growth:g} per depth above "
            f"{self.job_timeout_from_depth}"
        )

    @property
    def jobs_db(self) -> Path:
        """SQLite file of the job state (embedded mode)."""
        return self.data / "jobs.sqlite3"

    @property
    def queue_db(self) -> Path:
        """SQLite file of the Huey queue (embedded mode)."""
        if self.queue_url and self.queue_url.startswith("sqlite:///"):
            return Path(self.queue_url.removeprefix("sqlite:///"))
        return self.data / "queue.sqlite3"

    @property
    def dags_dir(self) -> Path:
        return self.data / "dags"

    @property
    def uploads_dir(self) -> Path:
        return self.data / "uploads"

    @property
    def tmp_dir(self) -> Path:
        """Scratch space on the data directory's file system (for atomic renames)."""
        return self.data / "tmp"

    @property
    def keys_path(self) -> Path:
        """The API key file."""
        return self.keys_file if self.keys_file is not None else self.data / "keys.json"

    def prepare(self) -> None:
        """Create the data directory and its subdirectories."""
        for path in (self.data, self.dags_dir, self.uploads_dir, self.tmp_dir):
            path.mkdir(parents=True, exist_ok=True)

    def to_env(self) -> dict[str, str]:
        """These settings as ``SVDAG_*`` variables, for a child process."""
        env: dict[str, str] = {}
        for name, value in self.model_dump().items():
            if value is None:
                continue
            env[f"SVDAG_{name.upper()}"] = str(value)
        return env

    def with_overrides(self, **values: Any) -> Settings:
        """A copy with the given non-``None`` values replaced (and validated)."""
        merged = self.model_dump()
        merged.update({k: v for k, v in values.items() if v is not None})
        return Settings.model_validate(merged)
