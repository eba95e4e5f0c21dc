"""``POST /build``: upload a mesh, get a content-addressed build job."""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any

import anyio
from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from svdag import format as svdag_format
from svdag_service.api.auth import Builder, Caller, rate_limited
from svdag_service.api.build_form import FORM_PROPERTIES, OPTION_FIELDS, parse_build_options
from svdag_service.api.deps import Services, ServicesDep
from svdag_service.api.fields import echo, parse_float, parse_int
from svdag_service.api.grid_uploads import DEPTH_TEXT, GRID_TYPES, grid_depth, upload_type
from svdag_service.api.models import JobOut
from svdag_service.api.problems import Problem, problem_responses, storage_problem
from svdag_service.api.upload import Upload, receive_upload
from svdag_service.api.upload_check import checked_upload
from svdag_service.builder.mesh import UPLOAD_TYPES, MeshError, detect_type
from svdag_service.builder.mesh_check import CheckRequest
from svdag_service.jobs.models import Job, JobStatus
from svdag_service.jobs.state import STATE_ERRORS
from svdag_service.operations.submission import (
    build_id,
    canonical_options,
    check_key_limits,
    submit,
)
from svdag_service.settings import Settings
from svdag_service.storage.disk import free_bytes

router = APIRouter(tags=["builds"])

_FORM_SCHEMA: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["mesh"],
                    "properties": {
                        "mesh": {
                            "type": "string",
                            "format": "binary",
                            "description": "the mesh file: "
                            + ", ".join(UPLOAD_TYPES)
                            + " (glTF self-contained; zip: an OBJ with its MTL and images, "
                            "or an ooc_svo_builder octree, NAME.octree and NAME.octreenodes "
                            "[and NAME.octreedata], told apart by its entries); binvox, vdb "
                            "and an octree zip are voxel grids: their set (VDB: active) "
                            "voxels are the DAG's, placed by the grid's own transform; its "
                            "name's extension sets the type",
                        },
                        "depth": {
                            "type": "integer",
                            "default": 10,
                            "description": DEPTH_TEXT,
                        },
                        "bounds": {
                            "type": "string",
                            "example": "-1,-1,-1,2",
                            "description": "x,y,z,side: the grid cube's min corner and side in "
                            "mesh units; default: fitted to the mesh",
                        },
                        **FORM_PROPERTIES,
                    },
                }
            }
        },
    }
}


_FIELDS = ("depth", "bounds", *OPTION_FIELDS)


def _refuse_unknown_fields(fields: Mapping[str, str]) -> None:
    unknown = sorted(set(fields) - set(_FIELDS))
    if unknown:
        named = ", ".join(echo(name) for name in unknown[:3])
        more = f" and {len(unknown) - 3} more" if len(unknown) > 3 else ""
        raise Problem(
            422, f"unknown form fields {named}{more}; the form takes mesh, {', '.join(_FIELDS)}"
        )


def parse_depth(text: str | None, services: Services) -> int:
    s = services.settings
    if text is None or text == "":
        return s.default_depth
    return _checked_depth(text, services)


def _checked_depth(text: str, services: Services) -> int:
    s = services.settings
    depth = parse_int(text)
    if depth is None:
        raise Problem(422, f"depth must be a decimal integer, not {echo(text)}")
    if not s.min_depth <= depth <= s.max_depth:
        raise Problem(
            422, f"depth {depth} is outside the accepted range {s.min_depth}..{s.max_depth}"
        )
    return depth


def _check_key_depth(caller: Caller, depth: int) -> None:
    """403 when the caller's key may not build ``depth`` (its ``--max-depth``)."""
    key = caller.key
    if key is not None and key.max_depth is not None and depth > key.max_depth:
        raise Problem(
            403,
            f"the API key {key.name!r} may build depths up to {key.max_depth}, not {depth}",
        )


def parse_bounds(text: str | None, depth: int) -> list[float] | None:
    if text is None or text == "":
        return None
    parts = text.split(",")
    parsed = [parse_float(p.strip()) for p in parts]
    values = [v for v in parsed if v is not None]
    if len(parts) != 4 or len(values) != 4:
        raise Problem(
            422,
            "bounds must be four numbers 'x,y,z,side' (the min corner and side), finite and "
            f"in decimal notation, not {echo(text)}",
        )
    if values[3] <= 0:
        raise Problem(422, f"the bounds' side must be positive, not {values[3]:g}")
    problem = svdag_format.grid_problem(
        (values[0], values[1], values[2]), values[3] / 2**depth, depth
    )
    if problem is not None:
        raise Problem(422, f"bounds {echo(text)} at depth {depth}: {problem}")
    return values


def _check_mesh(
    path: str, file_type: str, depth: int, bounds: list[float] | None, settings: Settings
) -> None:
    """Parse the upload where limits hold (a checker process): a Problem if it is unusable
    (422), too large (413), or cannot be checked (503, 500)."""
    checked_upload(CheckRequest(path, file_type, depth, bounds), settings, "Mesh")


def _check_free_space(settings: Settings) -> None:
    """507 at once, before the body is read, when the data directory is nearly full."""
    try:
        free = free_bytes(settings.data)
    except OSError as exc:
        raise storage_problem(exc, "for uploads") from None
    if free < settings.min_free_bytes:
        raise Problem(
            507,
            f"the service is low on disk space ({free // 2**20} MiB free, below "
            "SVDAG_MIN_FREE_BYTES) and takes no builds now; try again later",
            headers={"Retry-After": "300", "Connection": "close"},
        )


def _file_type(upload: Upload) -> str:
    """The upload's type by its name or bytes; 422 without a file, an empty one or an
    unknown type."""
    if upload.path is None:
        raise Problem(422, "the form has no file field named 'mesh'")
    if upload.size == 0:
        raise Problem(422, "the mesh file is empty")
    try:
        return detect_type(upload.head, upload.filename)
    except MeshError as exc:
        raise Problem(422, str(exc)) from None


async def _checked_upload(
    upload: Upload, services: Services, caller: Caller, extra: dict[str, Any]
) -> tuple[str, int, list[float] | None]:
    """The upload's type, depth and bounds, the form and the file checked (Problems)."""
    settings = services.settings
    text = upload.fields.get("depth")
    given = None if text in (None, "") else _checked_depth(str(text), services)
    depth = settings.default_depth if given is None else given
    if given is not None:
        _check_key_depth(caller, given)
    bounds = parse_bounds(upload.fields.get("bounds"), depth)
    file_type = _file_type(upload)
    assert upload.path is not None
    file_type = await upload_type(file_type, upload.path)
    if file_type in GRID_TYPES:
        depth = await grid_depth(
            file_type, upload.path, upload.size, given, upload.fields, extra, services
        )
        _check_key_depth(caller, depth)
        return file_type, depth, None
    _check_key_depth(caller, depth)
    if upload.size <= settings.check_upload_max_bytes:
        await anyio.to_thread.run_sync(
            _check_mesh,
            str(upload.path),
            file_type,
            depth,
            bounds,
            settings,
            limiter=services.check_limiter,
        )
    return file_type, depth, bounds


@router.post(
    "/build",
    status_code=202,
    response_model=JobOut,
    summary="Upload a mesh to build its DAG",
    description="Multipart form: `mesh` (file), `depth` (int), `bounds` ('x,y,z,side'), "
    "`colors` (bool), `color_error` (int 0..255) and `encoding` (svdag, or ssvdag: the DAG "
    "minimal under mirrors, about half the bytes). "
    "The file may also be a voxel grid: `.binvox`, `.vdb` (the grid named `density`, else "
    "the first; its active voxels) or a `.zip` of an ooc_svo_builder octree; it is built "
    "voxel for voxel at its own depth (or a larger `depth` given), without bounds or colours. "
    "The id is the content address of mesh, options and builder version: a new one is "
    "queued (202, Location: /jobs/{id}); one already built answers 200 with no new work; "
    "one queued or running answers 202 with the same id.",
    responses={
        200: {"model": JobOut, "description": "Already built: nothing new to do"},
        202: {"model": JobOut, "description": "Queued (new, or already queued or running)"},
        **problem_responses(
            400,
            413,
            415,
            422,
            408,
            429,
            503,
            507,
            e400="Malformed multipart body",
            e408="The body stalled (SVDAG_BODY_IDLE_SECONDS) or took too long "
            "(SVDAG_BODY_MAX_SECONDS)",
            e507="The data directory is full or below SVDAG_MIN_FREE_BYTES",
            e413="Mesh larger than SVDAG_MAX_UPLOAD_BYTES, or declaring more triangles than "
            "SVDAG_MAX_MESH_TRIANGLES, or needing too much memory or time to parse; a voxel "
            "grid with more set voxels than SVDAG_MAX_GRID_VOXELS, wider than 2^SVDAG_MAX_DEPTH, "
            "or an octree zip above SVDAG_MAX_ARCHIVE_BYTES uncompressed",
            e415="Not multipart/form-data",
            e422="Bad depth, bounds, colors, color_error or encoding, unsupported type, "
            "unparseable mesh or no triangles; a malformed voxel grid, a depth too small for "
            "it, or bounds or colors with one",
            e429="Too many builds a minute (SVDAG_RATE_BUILD) or too many jobs of this key at "
            "once; Retry-After says when",
            e503="The queue cannot be reached",
        ),
    },
    openapi_extra=_FORM_SCHEMA,
    dependencies=[Depends(rate_limited("build"))],
)
async def submit_build(request: Request, services: ServicesDep, caller: Builder) -> Response:
    settings = services.settings
    _check_free_space(settings)
    if caller.key is not None:
        await run_in_threadpool(check_key_limits, services.state, caller.key)
    upload = await receive_upload(request, settings)
    try:
        _refuse_unknown_fields(upload.fields)
        extra = parse_build_options(upload.fields)
        file_type, depth, bounds = await _checked_upload(upload, services, caller, extra)
        options_json = canonical_options(depth, bounds, file_type, extra)
        job = Job(
            id=build_id(upload.sha256, options_json),
            status=JobStatus.QUEUED,
            options=json.loads(options_json),
            filename=upload.filename,
            mesh_bytes=upload.size,
            created_at=time.time(),
        )
        assert upload.path is not None
        path, upload.path = upload.path, None  # submit moves or removes it
        try:
            done = await run_in_threadpool(submit, services, path, job, caller.owner)
        except OSError as exc:
            raise storage_problem(exc, "for the upload") from None
        except STATE_ERRORS as exc:
            raise Problem(503, f"the job could not be recorded ({type(exc).__name__})") from None
    finally:
        upload.discard()
    body = JobOut.of(done.job).model_dump(mode="json")
    headers = {"Location": f"/jobs/{done.job.id}"}
    return JSONResponse(body, status_code=200 if done.built else 202, headers=headers)
