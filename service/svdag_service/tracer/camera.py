"""The camera of ``render.png`` and of the browser viewer: one definition.

Everything is in grid coordinates (the grid is ``[0, N]^3``, ``N = 2^depth``, one unit a
voxel). A camera orbits a centre, looking at it, far enough for a sphere around what it
frames to fit the vertical field of view:

- **framing** ``"grid"``: the whole grid: centre ``N / 2``, distance ``1.02 r / sin(fov /
  2)`` for the sphere around the grid, ``r = sqrt(3) N / 2``. ``"box"`` (the default of
  ``render.png``): the box of the set voxels
  (:func:`svdag_service.tracer.layout.occupied_box`): centre its middle, and the least
  distance at which all its 8 corners are in the picture, times 1.05: for a corner at
  ``c`` from the centre, ``distance >= c.back + max(|c.right| / tan(hfov / 2), |c.up| /
  tan(fov / 2))`` (unit ``right`` and ``up``, ``tan(hfov / 2) = tan(fov / 2) width /
  height``). An empty DAG frames the grid either way.
- **direction**: ``y`` is up; azimuth turns about ``y`` (0 looks from ``+z`` towards
  ``-z``), elevation lifts the camera towards ``+y``:
  ``back = (cos el sin az, sin el, cos el cos az)``, ``eye = centre + distance back``,
  ``forward = -back``.
- **basis**: ``right = normalize(forward x world_up)``, ``up = right x forward``, with
  ``world_up = (0, 1, 0)``, or, straight above or below (``|cos el| < 1e-9``),
  ``(-sin az, 0, -cos az) sign(el)``. The image plane at distance 1 spans ``right`` scaled
  by ``tan(fov / 2) width / height`` and ``up`` scaled by ``tan(fov / 2)``: pixel
  ``(px, py)`` (rows top to bottom) looks along ``forward + u right + v up`` with
  ``u = 2 (px + 0.5) / width - 1`` and ``v = 1 - 2 (py + 0.5) / height``.
- **light**: directional, ``normalize(-0.35 right + 0.75 up - 0.55 forward)`` (unit
  ``right`` and ``up``): above the viewer's left shoulder.

The browser viewer (``svdag_service/web/static/camera.js``) implements the same formula
in JavaScript for its orbit controls, starts from the very numbers
``GET /dag/{id}/camera`` computes here, and the browser tests check that both agree.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

Vec = tuple[float, float, float]
Box = tuple[tuple[int, int, int], tuple[int, int, int]]  # voxels lo <= (i, j, k) < hi

FRAMINGS = ("box", "grid")
MARGIN = 1.02  # the grid's sphere is made this much larger
BOX_MARGIN = 1.05  # the distance that just fits the box's corners, made this much larger
LIGHT_WEIGHTS = (-0.35, 0.75, -0.55)  # of right, up and forward


@dataclass(frozen=True)
class Orbit:
    """Where a camera is: ``distance`` from ``centre`` (grid coordinates) at ``azimuth``
    and ``elevation`` (degrees), with a vertical field of view of ``fov`` degrees."""

    centre: Vec
    distance: float
    azimuth: float
    elevation: float
    fov: float


@dataclass(frozen=True)
class Camera:
    """A camera's rays, grid coordinates.

    Attributes:
        eye: the origin of every camera ray.
        forward: unit, the view direction.
        right, up: the image plane's half-width and half-height at distance 1 (so
            ``forward + u right + v up`` for ``u, v`` in ``[-1, 1]``).
        light: unit, towards the directional light.
        ao_radius: ambient-occlusion rays' length, voxels (``max(8, N / 32)``).
    """

    eye: Vec
    forward: Vec
    right: Vec
    up: Vec
    light: Vec
    ao_radius: float


def _add(a: Vec, b: Vec, s: float = 1.0) -> Vec:
    return (a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2])


def _scale(a: Vec, s: float) -> Vec:
    return (a[0] * s, a[1] * s, a[2] * s)


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(a: Vec) -> Vec:
    norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    return (a[0] / norm, a[1] / norm, a[2] / norm)


def _empty(box: Box | None) -> bool:
    return box is None or any(h <= lo for lo, h in zip(*box, strict=True))


def _directions(azimuth: float, elevation: float) -> tuple[Vec, Vec, Vec]:
    """``back`` (from the centre towards the eye), unit ``right`` and unit ``up``."""
    az, el = math.radians(azimuth), math.radians(elevation)
    back = (math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az))
    forward = _scale(back, -1.0)
    world_up: Vec = (0.0, 1.0, 0.0)
    if abs(math.cos(el)) < 1e-9:  # straight above or below: turn the view by azimuth
        world_up = _scale((-math.sin(az), 0.0, -math.cos(az)), math.copysign(1.0, el))
    right = _unit(_cross(forward, world_up))
    return back, right, _cross(right, forward)


def orbit(
    size: int,
    box: Box | None,
    framing: str,
    azimuth: float,
    elevation: float,
    fov: float,
    aspect: float = 4 / 3,
) -> Orbit:
    """The orbit that frames ``box`` (or the grid) from ``azimuth``, ``elevation`` (degrees)
    in a picture of ``aspect`` = width / height.

    Args:
        size: ``N``, voxels a side.
        box: the set voxels' box (``None`` or an empty box: the grid is framed).
        framing: ``"box"`` or ``"grid"``.
    """
    if framing not in FRAMINGS:
        raise ValueError(f"bad framing: {framing!r} (one of {', '.join(FRAMINGS)})")
    half_fov = math.radians(fov) / 2
    if framing == "grid" or box is None or _empty(box):
        half = size / 2
        radius = math.sqrt(3.0) / 2 * size
        return Orbit((half, half, half), radius / math.sin(half_fov) * MARGIN, azimuth,
                     elevation, fov)  # fmt: skip
    lo, hi = box
    centre = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2)
    back, right, up = _directions(azimuth, elevation)
    tan_v = math.tan(half_fov)
    tan_h = tan_v * aspect
    fit = 0.0
    for x, y, z in itertools.product(*zip(lo, hi, strict=True)):
        c = (x - centre[0], y - centre[1], z - centre[2])
        lateral = max(abs(_dot(c, right)) / tan_h, abs(_dot(c, up)) / tan_v)
        fit = max(fit, _dot(c, back) + lateral)
    return Orbit(centre, fit * BOX_MARGIN, azimuth, elevation, fov)


def basis(where: Orbit, width: int, height: int, size: int) -> Camera:
    """The rays of a ``width`` x ``height`` picture taken from ``where`` in a grid of
    ``size`` voxels a side."""
    back, right, up = _directions(where.azimuth, where.elevation)
    eye = _add(where.centre, back, where.distance)
    forward = _scale(back, -1.0)
    tan = math.tan(math.radians(where.fov) / 2)
    wr, wu, wf = LIGHT_WEIGHTS
    light = _unit(_add(_add(_scale(right, wr), up, wu), forward, wf))
    return Camera(
        eye=eye,
        forward=forward,
        right=_scale(right, tan * width / height),
        up=_scale(up, tan),
        light=light,
        ao_radius=max(8.0, size / 32),
    )
