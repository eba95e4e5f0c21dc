"""``POST /dag/{id}/rays`` (first hits of rays) and ``GET /dag/{id}/render.png`` (a picture).

Both trace on the API process's OpenCL device, in worker threads of its
:class:`~svdag_service.tracer.tracer.Tracer` (never on the event loop). An id that
is not stored answers like ``GET /dag/{id}``: 404 unknown, 409 not built yet, 422
failed.

Rays, in mesh coordinates: an ``application/x-npy`` body holds a float32 array of
shape (n, 6), a row ``ox oy oz dx dy dz``; the answer is an ``application/x-npy``
structured array of n records, ``t`` (``<f4``: the first hit is ``o + t d``;
``inf`` for a miss) and ``voxel`` (``<i4``, shape 3: ``i j k``, ``-1`` for a miss),
and for a DAG with colours ``color`` (``u1``, shape 3: the hit voxel's 8-bit sRGB, 0
for a miss). An ``application/json`` body ``{"origins": [[x, y, z], ...],
"directions": [...]}`` is answered ``{"t": [...], "voxel": [[i, j, k], ...]}`` (and
``"color": [[r, g, b], ...]``) with ``null`` for a miss.

Renders are cached in the store, beside the DAG, under a key of the DAG's ETag,
the parameters and :data:`RENDER_VERSION`; the key is the answer's ETag.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from collections.abc import Callable
from dataclasses import replace
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.api.auth import Reader, rate_limited
from svdag_service.api.bodies import timed_chunks
from svdag_service.api.camera_query import Azimuth, Elevation, Fov, Framing, Height, Width
from svdag_service.api.conditional import etag_matches
from svdag_service.api.dag_lookup import not_stored
from svdag_service.api.deps import Services, ServicesDep, TracerDep
from svdag_service.api.fields import content_length, loose_query
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.settings import Settings
from svdag_service.storage.store import OpenDag
from svdag_service.tracer import view
from svdag_service.tracer.tracer import Tracer, TracerUnavailable

router = APIRouter(tags=["rays"])
log = logging.getLogger("svdag.api")

NPY_TYPE = "application/x-npy"
PNG_TYPE = "image/png"
RAY_DTYPE = np.dtype([("t", "<f4"), ("voxel", "<i4", (3,))])
COLOR_RAY_DTYPE = np.dtype([("t", "<f4"), ("voxel", "<i4", (3,)), ("color", "u1", (3,))])
NPY_HEADER_MAX = 4096  # bytes of an .npy file before its data, at most
JSON_BYTES_PER_RAY = 400  # generous: six numbers of up to ~30 characters, and punctuation
RENDER_VERSION = 2  # 2: framing by the set voxels' box, anti-aliasing samples
DRAIN_BYTES = 8 * 1024 * 1024  # read this much of a body over the limit before the 413
RENDER_CACHE_CONTROL = "public, max-age=86400"
RENDER_HEADER = "X-Render-Cache"

# ----------------------------------------------------------------------------- bodies


async def _read_body(request: Request, settings: Settings, limit: int, what: str) -> bytes:
    """The request body, at most ``limit`` bytes (413 above, 408 when it stalls or drags).

    A body over the limit by at most ``DRAIN_BYTES`` is read to its end first, so that a
    client still sending it gets the 413 rather than a reset connection; a larger one is
    refused at once (and the connection closed).
    """
    length = content_length(request.headers.get("content-length"))
    too_big = Problem(
        413,
        f"the body is larger than {limit} bytes, the most {what} allowed; "
        "send fewer rays per request (SVDAG_MAX_RAYS_PER_REQUEST, SVDAG_MAX_JSON_RAYS)",
        headers={"Connection": "close"},
    )
    if length is not None and length > max(limit, DRAIN_BYTES):
        raise too_big
    chunks: list[bytes] = []
    size = 0
    async for chunk in timed_chunks(request, settings.body_idle_seconds, settings.body_max_seconds):
        size += len(chunk)
        if size > max(limit, DRAIN_BYTES):
            raise too_big
        if size <= limit:
            chunks.append(chunk)
    if size > limit:
        raise too_big
    return b"".join(chunks)


def _too_many(n: int, limit: int, how: str) -> Problem:
    return Problem(
        413,
        f"{n} rays in one request is above the limit of {limit} for {how}; "
        "split them into several requests",
        rays=n,
        limit=limit,
    )


def parse_npy_rays(body: bytes, limit: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """The rays of an ``.npy`` body: a float32 (n, 6) array, rows ``ox oy oz dx dy dz``.

    Returns:
        origins, directions: (n, 3) float32 each, mesh coordinates.

    Raises:
        Problem: 422 for anything but a finite float32 (n, 6) array (no pickles), 413
            for ``n > limit``.
    """
    stream = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, EOFError, SyntaxError, TypeError) as exc:
        raise Problem(422, f"the body is not an .npy array: {exc}", title="Bad rays") from None
    if dtype.kind != "f" or dtype.itemsize != 4 or dtype.fields is not None:
        raise Problem(
            422,
            f"the rays must be float32 (<f4), not {dtype.str}",
            title="Bad rays",
            dtype=dtype.str,
        )
    if len(shape) != 2 or shape[1] != 6:
        raise Problem(
            422,
            f"the rays must be an array of shape (n, 6): ox oy oz dx dy dz, not {tuple(shape)}",
            title="Bad rays",
            shape=list(shape),
        )
    n = int(shape[0])
    if n > limit:
        raise _too_many(n, limit, "application/x-npy")
    data = stream.read()
    if len(data) != 24 * n:
        raise Problem(
            422,
            f"the .npy data is {len(data)} bytes; its header says {n} x 6 float32 ({24 * n})",
            title="Bad rays",
        )
    flat = np.frombuffer(data, dtype=dtype)
    rays = (flat.reshape((n, 6), order="F") if fortran else flat.reshape((n, 6))).astype(np.float32)
    return _finite(rays[:, :3], rays[:, 3:])


def parse_json_rays(body: bytes, limit: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """The rays of a JSON body ``{"origins": [[x, y, z], ...], "directions": [...]}``.

    Returns:
        origins, directions: (n, 3) float64 each, mesh coordinates.

    Raises:
        Problem: 422 unless both are lists of n triples of finite numbers; 413 above ``limit``.
    """
    try:
        # Integers as floats: one of 400 digits is infinite (refused below), not an error.
        doc = json.loads(body, parse_int=float)
    except (ValueError, UnicodeDecodeError) as exc:
        raise Problem(422, f"the body is not JSON: {exc}", title="Bad rays") from None
    except RecursionError:
        raise Problem(422, "the JSON body is nested too deeply", title="Bad rays") from None
    if not isinstance(doc, dict) or "origins" not in doc or "directions" not in doc:
        raise Problem(
            422,
            'the JSON body must be an object {"origins": [[x, y, z], ...], "directions": [...]}',
            title="Bad rays",
        )
    arrays: list[NDArray[np.float64]] = []
    for name in ("origins", "directions"):
        value = doc[name]
        if not isinstance(value, list):
            raise Problem(422, f"{name} must be a list of [x, y, z]", title="Bad rays")
        if len(value) > limit:
            raise _too_many(len(value), limit, "application/json (send application/x-npy)")
        ok = all(
            isinstance(row, list)
            and len(row) == 3
            and all(isinstance(c, int | float) and not isinstance(c, bool) for c in row)
            for row in value
        )
        if not ok:
            raise Problem(422, f"{name} must be a list of [x, y, z] numbers", title="Bad rays")
        arrays.append(np.asarray(value, dtype=np.float64).reshape(-1, 3))
    origins, directions = arrays
    if origins.shape != directions.shape:
        raise Problem(
            422,
            f"{origins.shape[0]} origins but {directions.shape[0]} directions",
            title="Bad rays",
        )
    return _finite(origins, directions)


def _finite(origins: NDArray[Any], directions: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any]]:
    """The rays as they are, or 422 naming the first with a NaN or infinite component."""
    for name, a in (("origins", origins), ("directions", directions)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            raise Problem(
                422,
                f"{name} must be finite: ray {first} has {a[first].tolist()} "
                f"({int(bad.sum())} rays with NaN or infinite {name})",
                title="Bad rays",
                ray=first,
            )
    return origins, directions


def in_float32_range(
    header: bytes | memoryview, origins: NDArray[Any], directions: NDArray[Any]
) -> None:
    """422 naming the first ray whose grid coordinates (voxels, float32 in the tracer, see
    :meth:`svdag.grid.Grid.to_grid`) overflow float32: the tracer would answer a miss.

    Args:
        header: the start of the ``.svdag`` file (its header gives the grid).
        origins, directions: (n, 3) mesh coordinates, finite.
    """
    grid = Grid.from_header(svdag_format.read_header(header)[0])
    with np.errstate(over="ignore"):
        g_o, g_d = grid.to_grid(origins, directions)
    for name, a in (("origins", g_o), ("directions", g_d)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            raise Problem(
                422,
                f"{name} too large: ray {first} is {a[first].tolist()} in voxels of this DAG's "
                "grid, beyond float32 (3.4e38), the tracer's precision",
                title="Bad rays",
                ray=first,
            )


def npy_answer(
    t: NDArray[np.float32], voxel: NDArray[np.int32], color: NDArray[np.uint8] | None = None
) -> bytes:
    """An ``.npy`` file of (n,) records ``t <f4``, ``voxel <i4 (3,)`` (and ``color u1
    (3,)`` when ``color`` is given)."""
    out = np.empty(t.shape[0], dtype=RAY_DTYPE if color is None else COLOR_RAY_DTYPE)
    out["t"] = t
    out["voxel"] = voxel
    if color is not None:
        out["color"] = color
    buf = io.BytesIO()
    np.save(buf, out, allow_pickle=False)
    return buf.getvalue()


def json_answer(
    t: NDArray[np.float32], voxel: NDArray[np.int32], color: NDArray[np.uint8] | None = None
) -> bytes:
    """``{"t": [...], "voxel": [[i, j, k], ...]}`` (and ``"color": [[r, g, b], ...]`` when
    ``color`` is given), ``null`` for a miss (``t = inf``)."""
    hit = np.isfinite(t).tolist()
    doc: dict[str, list[Any]] = {
        "t": [float(v) if h else None for v, h in zip(t.tolist(), hit, strict=True)],
        "voxel": [v if h else None for v, h in zip(voxel.tolist(), hit, strict=True)],
    }
    if color is not None:
        doc["color"] = [c if h else None for c, h in zip(color.tolist(), hit, strict=True)]
    return json.dumps(doc, separators=(",", ":")).encode()


# ----------------------------------------------------------------------------- routes


async def _acquire(services: Services, dag_id: str) -> OpenDag:
    dag = services.cache.acquire(dag_id)
    if dag is None:
        raise await run_in_threadpool(not_stored, services, dag_id)
    return dag


def _unavailable(exc: TracerUnavailable) -> Problem:
    return Problem(503, f"this API process cannot trace: {exc}", title="No OpenCL device")


_RAYS_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            NPY_TYPE: {
                "schema": {"type": "string", "format": "binary"},
                "example": "an .npy file: float32, shape (n, 6), rows ox oy oz dx dy dz",
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": ["origins", "directions"],
                    "properties": {
                        name: {
                            "type": "array",
                            "items": {
                                "type": "array",
                                "items": {"type": "number"},
                                "minItems": 3,
                                "maxItems": 3,
                            },
                            "description": desc,
                        }
                        for name, desc in (
                            ("origins", "ray origins, mesh coordinates"),
                            ("directions", "ray directions, mesh units per unit of t"),
                        )
                    },
                }
            },
        },
    }
}

_RAYS_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "The first hit of each ray: t (the hit is origin + t direction) and "
        "the voxel, and for a DAG with colours the voxel's 8-bit sRGB colour; a miss is "
        "t = inf, voxel (-1, -1, -1), color (0, 0, 0) in .npy, null in JSON",
        "content": {
            NPY_TYPE: {
                "schema": {"type": "string", "format": "binary"},
                "example": "an .npy file: (n,) records t <f4, voxel <i4 (3,) "
                "[, color u1 (3,) for a DAG with colours]",
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "t": {"type": "array", "items": {"type": ["number", "null"]}},
                        "voxel": {
                            "type": "array",
                            "items": {
                                "type": ["array", "null"],
                                "items": {"type": "integer"},
                            },
                        },
                        "color": {
                            "type": "array",
                            "description": "for a DAG with colours: r, g, b (0..255)",
                            "items": {
                                "type": ["array", "null"],
                                "items": {"type": "integer", "minimum": 0, "maximum": 255},
                            },
                        },
                    },
                }
            },
        },
    },
    **problem_responses(
        404,
        409,
        413,
        415,
        422,
        429,
        503,
        e404="No such DAG (or evicted)",
        e409="Not built yet; the body has the job's status",
        e413="More rays than the limit of one request",
        e429="Too many ray requests a minute (SVDAG_RATE_RAYS); Retry-After says when",
        e415="The body is neither application/x-npy nor application/json",
        e422="Malformed rays (dtype, shape, NaN, not .npy or JSON), or the build failed",
        e503="This API process has no OpenCL device",
    ),
}


@router.post(
    "/dag/{dag_id}/rays",
    summary="Trace rays through a DAG: first hit t and voxel of each",
    response_class=Response,
    responses=_RAYS_RESPONSES,
    openapi_extra=_RAYS_BODY,
    dependencies=[Depends(rate_limited("rays"))],
)
async def post_rays(
    dag_id: str, request: Request, services: ServicesDep, tracer: TracerDep, caller: Reader
) -> Response:
    settings = services.settings
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind not in (NPY_TYPE, "application/json"):
        raise Problem(
            415,
            f"send the rays as {NPY_TYPE} (float32, shape (n, 6)) or application/json, "
            f"not {kind or 'no content type'}",
        )
    dag = await _acquire(services, dag_id)
    try:
        if kind == NPY_TYPE:
            limit = settings.max_rays_per_request
            body = await _read_body(
                request, settings, NPY_HEADER_MAX + 24 * limit, "for these rays"
            )
            origins, directions = await run_in_threadpool(parse_npy_rays, body, limit)
        else:
            limit = settings.max_json_rays
            body = await _read_body(
                request, settings, 64 + JSON_BYTES_PER_RAY * limit, "for JSON rays"
            )
            origins, directions = await run_in_threadpool(parse_json_rays, body, limit)
        await run_in_threadpool(in_float32_range, dag.view, origins, directions)
        try:
            t, voxel, color = await tracer.trace(dag, origins, directions)
        except TracerUnavailable as exc:
            raise _unavailable(exc) from None
        except ValueError as exc:  # a ray float32 cannot answer (see tracing.trace)
            raise Problem(422, str(exc), title="Bad rays") from None
    finally:
        services.cache.release(dag)
    if kind == NPY_TYPE:
        return Response(await run_in_threadpool(npy_answer, t, voxel, color), media_type=NPY_TYPE)
    return Response(
        await run_in_threadpool(json_answer, t, voxel, color), media_type="application/json"
    )


def render_key(etag: str, params: dict[str, Any]) -> str:
    """The cache key of a render: sha256 (32 hex digits) of the DAG's ETag, the
    parameters and :data:`RENDER_VERSION`."""
    canon = {k: (float(v) + 0.0 if isinstance(v, float) else v) for k, v in sorted(params.items())}
    text = json.dumps(
        {"dag": etag, "params": canon, "version": RENDER_VERSION},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@router.get(
    "/dag/{dag_id}/render.png",
    summary="A picture of a DAG, rendered by the tracer",
    response_class=Response,
    responses={
        200: {
            "content": {PNG_TYPE: {"schema": {"type": "string", "format": "binary"}}},
            "description": "The PNG (8-bit RGB); the X-Render-Cache header says hit or miss",
        },
        304: {"description": "Not modified: If-None-Match matched the ETag"},
        **problem_responses(
            404,
            409,
            422,
            429,
            503,
            e404="No such DAG (or evicted)",
            e409="Not built yet; the body has the job's status",
            e422="Bad parameters (size, angles, ao), or the build failed",
            e429="Too many renders a minute (SVDAG_RATE_RENDER); Retry-After says when",
            e503="This API process has no OpenCL device",
        ),
    },
    dependencies=[Depends(rate_limited("render"))],
)
async def get_render(
    dag_id: str,
    request: Request,
    services: ServicesDep,
    tracer: TracerDep,
    caller: Reader,
    width: Width = view.DEFAULT_WIDTH,
    height: Height = view.DEFAULT_HEIGHT,
    azimuth: Azimuth = view.DEFAULT_AZIMUTH,
    elevation: Elevation = view.DEFAULT_ELEVATION,
    fov: Fov = view.DEFAULT_FOV,
    shadows: Annotated[bool, Query(description="hard shadows of a directional light")] = True,
    ao: Annotated[int, Query(ge=0, le=256, description="ambient-occlusion rays per pixel")] = 0,
    samples: Annotated[
        int | None,
        Query(
            ge=1,
            le=view.MAX_SAMPLES,
            description="anti-aliasing samples per pixel; default 4 up to 1920x1080 pixels "
            "(fewer where the render would pass SVDAG_RENDER_MAX_RAYS), 1 above",
        ),
    ] = None,
    framing: Framing = "box",
) -> Response:
    wanted = _render_view(
        request,
        services.settings,
        lambda: view.View(
            width, height, azimuth, elevation, fov, shadows, ao, samples or 1, framing
        ),
        samples is None,
    )
    dag = await _acquire(services, dag_id)
    try:
        key = render_key(dag.stored.etag, wanted.as_dict())
        headers = {"ETag": f'"{key}"', "Cache-Control": RENDER_CACHE_CONTROL}
        inm = request.headers.get("if-none-match")
        if inm is not None and etag_matches(inm, headers["ETag"]):
            return Response(status_code=304, headers=headers)
        png = await run_in_threadpool(services.store.get_render, dag_id, key)
        headers[RENDER_HEADER] = "miss" if png is None else "hit"
        if png is None:
            png = await _render_and_store(services, tracer, dag, key, wanted)
    finally:
        services.cache.release(dag)
    return Response(png, media_type=PNG_TYPE, headers=headers)


def _render_view(
    request: Request, settings: Settings, asked_view: Callable[[], view.View], auto_samples: bool
) -> view.View:
    """The checked :class:`~view.View` that ``asked_view`` makes, its angles quantized
    (:meth:`~view.View.quantized`) and its samples chosen when the request named none;
    422 for any parameter outside the limits of these settings."""
    loose = loose_query(
        request.query_params,
        ("width", "height", "ao", "samples"),
        ("azimuth", "elevation", "fov"),
    )
    if loose is not None:
        raise Problem(422, loose, title="Bad render parameters")
    try:
        asked = asked_view()
    except ValueError as exc:
        raise Problem(
            422, f"{exc} (angles are finite degrees)", title="Bad render parameters"
        ) from None
    _check_render(settings, asked)
    wanted = asked
    if auto_samples:
        per_pixel = 1 + int(asked.shadows) + asked.ao  # rays of one sample of a pixel
        samples = view.default_samples(
            asked.width, asked.height, per_pixel, settings.render_max_rays
        )
        wanted = replace(asked, samples=min(samples, settings.render_max_samples))
    if wanted.rays > settings.render_max_rays:
        raise Problem(
            422,
            f"this render would trace {wanted.rays:,} rays (width * height * samples * (1 + "
            f"shadows + ao)); the most is {settings.render_max_rays:,}: make it smaller or use "
            "fewer samples or ao rays",
            title="Bad render parameters",
        )
    return wanted.quantized()


def _check_render(settings: Settings, asked: view.View) -> None:
    for name, size in (("width", asked.width), ("height", asked.height)):
        if size > settings.render_max_size:
            raise Problem(
                422,
                f"{name} {size} is above the largest render size, "
                f"{settings.render_max_size} pixels",
                title="Bad render parameters",
            )
    for name, value, most, what in (
        ("ao", asked.ao, settings.render_max_ao, "ambient-occlusion rays per pixel"),
        ("samples", asked.samples, settings.render_max_samples, "anti-aliasing samples a pixel"),
    ):
        if value > most:
            raise Problem(
                422, f"{name} {value} is above the most {what}, {most}",
                title="Bad render parameters",
            )  # fmt: skip


async def _render_and_store(
    services: Services, tracer: Tracer, dag: OpenDag, key: str, wanted: view.View
) -> bytes:
    try:
        png = await tracer.render(dag, wanted)
    except TracerUnavailable as exc:
        raise _unavailable(exc) from None
    except ValueError as exc:  # a DAG the tracer cannot render (beyond its depth or size)
        raise Problem(422, f"this DAG cannot be rendered: {exc}", title="Bad DAG") from None
    store = services.store

    def keep() -> None:
        try:
            kept = store.put_render(
                dag.stored.id, key, png, keep=services.settings.render_cache_per_dag
            )
        except OSError as exc:  # a cache: the picture is answered all the same
            log.warning("render of %s not cached: %s", dag.stored.id, exc.strerror)
            return
        if kept and store.max_bytes > 0:
            store.enforce_quota(protect={dag.stored.id}, on_evict=services.state.delete)

    await run_in_threadpool(keep)
    return png
