"""``GET /dag/{id}/export/{format}``: a stored DAG as another program's file.

Formats (:mod:`svdag.export`, ``docs/export.md``): ``vdb`` (OpenVDB), ``vdb-levelset``
(an OpenVDB level set of the voxels' surface), ``hashdag`` and
``hashdag-colors`` (HashDAG's basic DAG and its uncompressed colours), ``binvox``. An
id that is not stored answers like ``GET /dag/{id}``: 404 unknown, 409 not built yet,
422 failed.

Exports are cached in the store beside the DAG, as renders are, under a key of the
DAG's ETag, the format and :data:`EXPORT_VERSION` (the answer's ETag): they count
toward the store quota and go with the DAG. A miss is made in a worker thread (one
export at a time per API process), into a file under the store's scratch directory,
then moved into the cache; every answer streams the cached file from disk.

Bounded before anything is spent: the DAG file (``SVDAG_EXPORT_MAX_DAG_BYTES``), binvox's
grid (``SVDAG_EXPORT_BINVOX_MAX_RESOLUTION``, at most 1024^3: dense) and the export's
size (``SVDAG_EXPORT_MAX_BYTES``, estimated from the DAG, then held while writing) are
refused with 422; a VDB export also has ``SVDAG_EXPORT_MAX_SECONDS``. The OpenAPI
document declares the values (``x-limits``, :mod:`~svdag_service.api.openapi`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import uuid
from collections.abc import AsyncIterator
from pathlib import Path
from typing import IO, Annotated, Any, Literal

import anyio
from fastapi import APIRouter, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse

from svdag import DAG
from svdag import export as exporters
from svdag.format import read_header
from svdag_service.api.auth import Reader
from svdag_service.api.conditional import etag_matches
from svdag_service.api.dag_lookup import not_stored
from svdag_service.api.deps import Services, ServicesDep
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.settings import Settings
from svdag_service.storage.store import OpenDag

router = APIRouter(tags=["exports"])

EXPORT_VERSION = 2  # 2: VDB voxel grids written by svdag (vdb_file), not by OpenVDB
EXPORT_CACHE_PER_DAG = 8
EXPORT_HEADER = "X-Export-Cache"
CACHE_CONTROL = "public, max-age=31536000, immutable"
CHUNK = 1 << 20

ExportFormat = Literal["vdb", "vdb-levelset", "hashdag", "hashdag-colors", "binvox"]
SUFFIX: dict[str, str] = {
    "vdb": "vdb",
    "vdb-levelset": "surface.vdb",
    "hashdag": "basic_dag.dag.bin",
    "hashdag-colors": "basic_dag.uncompressed_colors.bin",
    "binvox": "binvox",
}


def export_key(etag: str, fmt: str) -> str:
    """The cache key of an export: sha256 (32 hex digits) of the DAG's ETag, the format
    and :data:`EXPORT_VERSION`."""
    text = json.dumps({"dag": etag, "format": fmt, "version": EXPORT_VERSION}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _refuse_early(dag: OpenDag, fmt: str, settings: Settings) -> None:
    """422 for what the file's size and header already tell."""
    if dag.stored.size > settings.export_max_dag_bytes:
        raise Problem(
            422,
            f"the DAG file is {dag.stored.size} bytes; exports are made of DAGs up to "
            f"{settings.export_max_dag_bytes} bytes (SVDAG_EXPORT_MAX_DAG_BYTES; download "
            "the .svdag and export it with `svdag export`)",
            title="Export too large",
        )
    header = read_header(dag.view[: 16 + int.from_bytes(dag.view[8:16], "little")])[0]
    depth = int(header["depth"])
    most = min(settings.export_binvox_max_resolution, exporters.MAX_RESOLUTION)
    if fmt == "binvox" and (1 << depth) > most:
        raise Problem(
            422,
            f"binvox is dense: a {1 << depth}^3 grid (depth {depth}) is above the largest "
            f"it exports, {most}^3 (SVDAG_EXPORT_BINVOX_MAX_RESOLUTION); export vdb or "
            "hashdag",
            title="Export too large",
        )


def _loaded(dag: OpenDag, fmt: str, settings: Settings) -> DAG:
    """The DAG; 404 for a colours file of a DAG without colours (it has none), 422 for an
    export that would pass the size limit."""
    loaded = DAG(dag.view)
    if fmt == "hashdag-colors" and not loaded.has_colors:
        raise Problem(
            404,
            "this DAG has no colours (build it with colors=true): there is no colours file",
            title="No colours",
        )
    size = exporters.estimate_bytes(loaded, fmt)
    limit = settings.export_max_bytes
    if size > limit:
        raise Problem(
            422,
            f"this {fmt} export would be about {size} bytes, above the limit of "
            f"{limit} bytes (SVDAG_EXPORT_MAX_BYTES)",
            title="Export too large",
            estimated_bytes=size,
            limit=limit,
        )
    return loaded


def _write(loaded: DAG, fmt: str, target: Path, settings: Settings) -> None:
    limit = settings.export_max_bytes
    try:
        if fmt in ("vdb", "vdb-levelset"):
            exporters.export_vdb(
                loaded,
                target,
                limit=limit,
                timeout=settings.export_max_seconds,
                level_set=fmt == "vdb-levelset",
            )
        else:
            exporters.export(loaded, fmt, target, limit=limit)
    except exporters.MissingDependency as exc:
        raise Problem(
            503, f"this service cannot export {fmt}: {exc}", title="Missing program"
        ) from None
    except exporters.ExportTooLarge as exc:
        raise Problem(422, str(exc), title="Export too large") from None
    except exporters.ExportError as exc:
        raise Problem(503, f"the {fmt} export failed: {exc}", title="Export failed") from None


def _make(services: Services, dag: OpenDag, fmt: str, key: str) -> Path:
    """Export the DAG into the store's cache (a worker thread); the cached file."""
    settings = services.settings
    _refuse_early(dag, fmt, settings)
    loaded = _loaded(dag, fmt, settings)
    store = services.store
    part = store.tmp_dir / f"export-{key}-{uuid.uuid4().hex}.part"
    try:
        _write(loaded, fmt, part, settings)
        path = store.put_export(dag.stored.id, key, SUFFIX[fmt], part, keep=EXPORT_CACHE_PER_DAG)
    finally:
        part.unlink(missing_ok=True)
    if path is None:
        raise Problem(404, f"DAG {dag.stored.id} was removed while it was exported")
    if store.max_bytes > 0:
        store.enforce_quota(protect={dag.stored.id}, on_evict=services.state.delete)
    return path


def export_limits(settings: Settings) -> dict[str, Any]:
    """The export limits of ``settings`` as the OpenAPI document's ``x-limits`` declares
    them (:mod:`~svdag_service.api.openapi`)."""
    return {
        "max_bytes": settings.export_max_bytes,
        "max_dag_bytes": settings.export_max_dag_bytes,
        "binvox_max_resolution": min(
            settings.export_binvox_max_resolution, exporters.MAX_RESOLUTION
        ),
        "vdb_max_seconds": settings.export_max_seconds,
    }


def _limiter(request: Request) -> anyio.CapacityLimiter:
    """This process's export limiter: one export made at a time."""
    state = request.app.state
    limiter: anyio.CapacityLimiter | None = getattr(state, "export_limiter", None)
    if limiter is None:
        limiter = anyio.CapacityLimiter(1)
        state.export_limiter = limiter
    return limiter


async def _open_export(
    request: Request, services: Services, dag: OpenDag, fmt: str, key: str
) -> tuple[IO[bytes], bool]:
    """The cached export, open (made first on a miss), and whether it was a hit."""
    path = services.store.export_path(dag.stored.id, key, SUFFIX[fmt])
    with contextlib.suppress(FileNotFoundError):
        return open(path, "rb"), True
    made = await anyio.to_thread.run_sync(_make, services, dag, fmt, key, limiter=_limiter(request))
    return open(made, "rb"), False


async def _stream(f: IO[bytes]) -> AsyncIterator[bytes]:
    try:
        while data := await anyio.to_thread.run_sync(f.read, CHUNK):
            yield data
    finally:
        f.close()


_EXPORT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "description": "The exported file (docs/export.md), streamed; the X-Export-Cache "
        "header says hit or miss. At most SVDAG_EXPORT_MAX_BYTES (x-limits.max_bytes).",
        "headers": {"Content-Length": {"schema": {"type": "integer"}}},
    },
    304: {"description": "Not modified: If-None-Match matched the ETag"},
    **problem_responses(
        404,
        409,
        422,
        503,
        e404="No such DAG (or evicted), or hashdag-colors of a DAG without colours",
        e409="Not built yet; the body has the job's status",
        e422="Unknown format, the build failed, binvox above "
        "SVDAG_EXPORT_BINVOX_MAX_RESOLUTION^3 (at most 1024^3), the DAG above "
        "SVDAG_EXPORT_MAX_DAG_BYTES or the export above SVDAG_EXPORT_MAX_BYTES (the values: "
        "x-limits)",
        e503="A program the export needs is missing here (vdb-levelset: python3-openvdb; "
        "vdb is written by svdag itself), or the export failed or took too long",
    ),
}


@router.get(
    "/dag/{dag_id}/export/{format}",
    summary="A DAG as an OpenVDB, HashDAG or binvox file",
    response_class=Response,
    responses=_EXPORT_RESPONSES,
    openapi_extra={"x-limits": {}},  # the settings' values: svdag_service.api.openapi
)
async def get_export(
    dag_id: str,
    format: Annotated[
        ExportFormat,
        PathParam(
            description="vdb (.vdb: a BoolGrid of the voxels, with colours a Vec3SGrid), "
            "vdb-levelset (.surface.vdb: a FloatGrid narrow band level set of the voxels' "
            "surface, grid 'surface', half-width 3 voxels), hashdag (.basic_dag.dag.bin), "
            "hashdag-colors (.basic_dag.uncompressed_colors.bin) or binvox (.binvox, up to "
            "1024^3)"
        ),
    ],
    request: Request,
    services: ServicesDep,
    caller: Reader,
) -> Response:
    cache = services.cache
    dag = cache.acquire(dag_id)
    if dag is None:
        raise await anyio.to_thread.run_sync(not_stored, services, dag_id)
    try:
        key = export_key(dag.stored.etag, format)
        headers = {"ETag": f'"{key}"', "Cache-Control": CACHE_CONTROL}
        inm = request.headers.get("if-none-match")
        if inm is not None and etag_matches(inm, headers["ETag"]):
            return Response(status_code=304, headers=headers)
        f, hit = await _open_export(request, services, dag, format, key)
    finally:
        cache.release(dag)
    headers[EXPORT_HEADER] = "hit" if hit else "miss"
    headers["Content-Length"] = str(os.fstat(f.fileno()).st_size)
    headers["Content-Disposition"] = f'attachment; filename="{dag_id}.{SUFFIX[format]}"'
    return StreamingResponse(_stream(f), media_type="application/octet-stream", headers=headers)
