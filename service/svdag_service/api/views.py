"""``GET /dag/{id}/camera``: the camera of ``render.png`` for the same parameters, as numbers.

The browser viewer (``GET /view/{id}``) starts from this camera, so that it and
``render.png`` show the same picture; both come from :mod:`svdag_service.tracer.camera`.
Everything is in grid coordinates (voxels; mesh = origin + voxel_size * grid). No OpenCL
device is needed: the set voxels' box is read from the stored payload.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.api.auth import Reader
from svdag_service.api.camera_query import Azimuth, Elevation, Fov, Framing, Height, Width
from svdag_service.api.dag_lookup import not_stored
from svdag_service.api.deps import ServicesDep, TracerDep
from svdag_service.api.fields import loose_query
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.storage.store import OpenDag
from svdag_service.tracer import camera, view
from svdag_service.tracer.camera import Box
from svdag_service.tracer.tracer import Tracer

router = APIRouter(tags=["rays"])


def _grid_and_box(tracer: Tracer, dag: OpenDag) -> tuple[Grid, Box]:
    """The DAG's grid (from its header) and its set voxels' box (blocking)."""
    grid = Grid.from_header(svdag_format.read_header(dag.view)[0])
    return grid, tracer.box(dag)


class OrbitOut(BaseModel):
    centre: list[float] = Field(description="the point the camera looks at, grid coordinates")
    distance: float = Field(description="of the eye from the centre, voxels")
    azimuth: float = Field(description="degrees about +y; 0 looks from +z")
    elevation: float = Field(description="degrees above the horizon")
    fov: float = Field(description="vertical field of view, degrees")


class CameraOut(BaseModel):
    """A camera of ``render.png`` (``svdag_service.tracer.camera``): pixel ``(px, py)``
    (rows top to bottom) looks from ``eye`` along ``forward + u right + v up``, ``u = 2 (px +
    0.5) / width - 1``, ``v = 1 - 2 (py + 0.5) / height``; grid coordinates."""

    width: int
    height: int
    framing: Literal["box", "grid"]
    depth: int
    size: int = Field(description="voxels a side, 2^depth")
    origin: list[float] = Field(description="mesh coordinates of the grid's min corner")
    voxel_size: float = Field(description="mesh units")
    box_lo: list[int] = Field(description="lowest voxel of the set voxels' box")
    box_hi: list[int] = Field(description="one past the highest voxel of that box")
    orbit: OrbitOut
    eye: list[float]
    forward: list[float] = Field(description="unit")
    right: list[float] = Field(description="half the image plane's width at distance 1")
    up: list[float] = Field(description="half the image plane's height at distance 1")
    light: list[float] = Field(description="unit, towards the directional light")


@router.get(
    "/dag/{dag_id}/camera",
    response_model=CameraOut,
    summary="The camera of render.png for these parameters (what the viewer starts from)",
    responses=problem_responses(
        404,
        409,
        422,
        e404="No such DAG (or evicted)",
        e409="Not built yet; the body has the job's status",
        e422="Bad parameters, or the build failed",
    ),
)
async def get_camera(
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
    framing: Framing = "box",
) -> CameraOut:
    loose = loose_query(request.query_params, ("width", "height"), ("azimuth", "elevation", "fov"))
    if loose is not None:
        raise Problem(422, loose, title="Bad camera parameters")
    try:
        # Quantized as render.png's view is, so that both take the very same camera.
        wanted = view.View(width, height, azimuth, elevation, fov, framing=framing).quantized()
    except ValueError as exc:
        raise Problem(
            422, f"{exc} (angles are finite degrees)", title="Bad camera parameters"
        ) from None
    dag = services.cache.acquire(dag_id)
    if dag is None:
        raise await run_in_threadpool(not_stored, services, dag_id)
    try:
        grid, box = await run_in_threadpool(_grid_and_box, tracer, dag)
    finally:
        services.cache.release(dag)
    where = camera.orbit(
        grid.size, box, framing, wanted.azimuth, wanted.elevation, wanted.fov, width / height
    )
    c = camera.basis(where, width, height, grid.size)
    return CameraOut(
        width=width,
        height=height,
        framing=framing,
        depth=grid.depth,
        size=grid.size,
        origin=list(grid.origin),
        voxel_size=grid.voxel_size,
        box_lo=list(box[0]),
        box_hi=list(box[1]),
        orbit=OrbitOut(
            centre=list(where.centre),
            distance=where.distance,
            azimuth=where.azimuth,
            elevation=where.elevation,
            fov=where.fov,
        ),
        eye=list(c.eye),
        forward=list(c.forward),
        right=list(c.right),
        up=list(c.up),
        light=list(c.light),
    )
