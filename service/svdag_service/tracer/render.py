"""Pictures of a DAG, rendered by the OpenCL tracer (``opencl/svdag_opencl/trace.cl``).

A camera orbits the centre of the set voxels' box (or of the grid), looking at it,
far enough for its bounding sphere to fit the vertical field of view
(:mod:`svdag_service.tracer.camera`, which the browser viewer shares). ``y`` is up:
azimuth turns about the ``y`` axis (0 looks from ``+z`` towards ``-z``), elevation
lifts the camera towards ``+y``. Anti-aliasing traces the picture once per sample,
the image shifted by a sub-pixel offset, and averages the samples in linear light.
Faces are shaded by their albedo (a DAG's colours, found by the tracer with the
camera rays, sRGB decoded to linear; a tint per axis for a DAG without) times Lambert
lighting from a directional light above the viewer's left shoulder; optional hard
shadows (one secondary ray per lit pixel) and ambient occlusion (``ao`` rays per
pixel, cosine distributed, of length 1/32 of the grid and at least 8 voxels). The
PNG is written with zlib alone.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any, NamedTuple

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import (
    CAMERA_AO_RADIUS,
    CAMERA_EYE,
    CAMERA_FLOATS,
    CAMERA_FORWARD,
    CAMERA_LIGHT,
    CAMERA_RIGHT,
    CAMERA_UP,
)
from svdag_opencl.device import get_context

from svdag.grid import Grid
from svdag_service.tracer import camera as camera_model
from svdag_service.tracer import tracing as trace
from svdag_service.tracer.layout import Box
from svdag_service.tracer.view import (
    DEFAULT_AZIMUTH,
    DEFAULT_ELEVATION,
    DEFAULT_FOV,
    DEFAULT_HEIGHT,
    DEFAULT_WIDTH,
    View,
    validate,
)

SLICE_RAYS = 1 << 20  # rays of one slice of a picture (camera and secondary rays)


def camera(
    grid: Grid,
    width: int,
    height: int,
    azimuth: float,
    elevation: float,
    fov: float,
    box: Box | None = None,
    framing: str = "grid",
) -> NDArray[np.float32]:
    """The render kernels' camera, grid coordinates (see render.h), as
    :mod:`svdag_service.tracer.camera` defines it (``box``: the set voxels' box, framed
    when ``framing`` is ``"box"``).

    Returns:
        (CAMERA_FLOATS,) float32, at the offsets ``CAMERA_*`` of
        :mod:`svdag_opencl.constants`: eye (3), forward (3, unit), right (3) and up (3)
        scaled to the half-width and half-height of the image plane at distance 1, light
        (3, unit, towards the light), ambient-occlusion ray length (voxels).
    """
    where = camera_model.orbit(grid.size, box, framing, azimuth, elevation, fov, width / height)
    c = camera_model.basis(where, width, height, grid.size)
    cam = np.empty(CAMERA_FLOATS, dtype=np.float32)
    for at, vec in (
        (CAMERA_EYE, c.eye),
        (CAMERA_FORWARD, c.forward),
        (CAMERA_RIGHT, c.right),
        (CAMERA_UP, c.up),
        (CAMERA_LIGHT, c.light),
    ):
        cam[at : at + 3] = vec
    cam[CAMERA_AO_RADIUS] = c.ao_radius
    return cam


def jitter(samples: int) -> NDArray[np.float64]:
    """Sub-pixel offsets of ``samples`` anti-aliasing samples: (samples, 2) in pixels,
    within (-0.5, 0.5); the pixel's centre for one, else the Halton (2, 3) points."""
    if samples == 1:
        return np.zeros((1, 2))

    def halton(i: int, base: int) -> float:
        f, r = 1.0, 0.0
        while i:
            f /= base
            r += f * (i % base)
            i //= base
        return r

    return np.array([[halton(i, 2) - 0.5, halton(i, 3) - 0.5] for i in range(1, samples + 1)])


def _shifted(cam: NDArray[np.float32], dx: float, dy: float, width: int, height: int) -> Any:
    """The camera with its image moved ``dx``, ``dy`` pixels (right, down): ``forward``
    gains the shift, so ``pixel_direction`` (render.h) aims every ray off its centre."""
    out = cam.copy()
    right = cam[CAMERA_RIGHT : CAMERA_RIGHT + 3].astype(np.float64)
    up = cam[CAMERA_UP : CAMERA_UP + 3].astype(np.float64)
    forward = cam[CAMERA_FORWARD : CAMERA_FORWARD + 3].astype(np.float64)
    out[CAMERA_FORWARD : CAMERA_FORWARD + 3] = (
        forward + (2 * dx / width) * right - (2 * dy / height) * up
    )
    return out


def camera_rays(
    grid: Grid, width: int, height: int, azimuth: float, elevation: float, fov: float
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The primary rays of the kernel's camera, computed on the host.

    Returns:
        origins, directions: (height * width, 3) float32, grid coordinates, rows top to
        bottom (for tests and for tracing with :func:`trace.trace_grid`).
    """
    cam = camera(grid, width, height, azimuth, elevation, fov)
    u = (2.0 * (np.arange(width, dtype=np.float32) + 0.5) / width - 1.0).astype(np.float32)
    v = (1.0 - 2.0 * (np.arange(height, dtype=np.float32) + 0.5) / height).astype(np.float32)
    uu, vv = np.meshgrid(u, v)
    forward, right, up, eye = (
        cam[at : at + 3] for at in (CAMERA_FORWARD, CAMERA_RIGHT, CAMERA_UP, CAMERA_EYE)
    )
    d = forward + uu[..., None] * right + vv[..., None] * up
    origins = np.broadcast_to(eye, d.shape).reshape(-1, 3)
    return np.ascontiguousarray(origins), d.reshape(-1, 3).astype(np.float32)


def render_rgb(
    dag: trace.DagSource | trace.DeviceDag,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    azimuth: float = DEFAULT_AZIMUTH,
    elevation: float = DEFAULT_ELEVATION,
    fov: float = DEFAULT_FOV,
    shadows: bool = True,
    ao: int = 0,
    samples: int = 1,
    framing: str = "grid",
) -> NDArray[np.uint8]:
    """Render a DAG: (height, width, 3) uint8 RGB, rows top to bottom.

    Args: see :func:`validate`; ``shadows`` casts a shadow ray from each lit hit;
        ``samples`` anti-aliasing samples a pixel (:func:`jitter`; their colours are
        averaged in linear light); ``framing`` ``"box"`` or ``"grid"``
        (:mod:`svdag_service.tracer.camera`).

    The picture is traced a slice of pixels at a time, each slice in three passes
    (``render_primary``, ``render_secondary``, ``render_shade`` of render.h) whose
    rays go through ``trace_rays_simd``; a slice holds at most :data:`SLICE_RAYS`
    rays.
    """
    validate(width, height, azimuth, elevation, fov, ao)
    d_dag = trace.load_dag(dag)
    cam = camera(d_dag.grid, width, height, azimuth, elevation, fov, d_dag.box, framing)
    k = int(shadows) + ao  # secondary rays per pixel
    pixels = width * height
    per_slice = min(pixels, max(1, SLICE_RAYS // (1 + k)))
    buffers = _render_buffers(cam, per_slice, k, pixels, colors=d_dag.has_colors)
    passes = _Passes(d_dag, width, height, int(shadows), ao)
    dev = get_context()
    out = np.empty((height, width, 3), dtype=np.uint8)
    offsets = jitter(samples)
    linear = np.zeros((height, width, 3), dtype=np.float32) if samples > 1 else None
    for dx, dy in offsets:
        if linear is not None:
            cl.enqueue_copy(dev.queue, buffers.camera, _shifted(cam, dx, dy, width, height))
        for first in range(0, pixels, per_slice):
            passes.render_slice(buffers, first, min(per_slice, pixels - first))
        cl.enqueue_copy(dev.queue, out, buffers.rgb)
        dev.queue.finish()
        if linear is not None:
            linear += _TO_LINEAR[out]
    if linear is None:
        return out
    return _from_linear(linear / len(offsets))


# sRGB-like gamma 2.2 of render_shade, both ways: averages of samples are taken in light.
_TO_LINEAR = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)


def _from_linear(light: NDArray[np.floating[Any]]) -> NDArray[np.uint8]:
    encoded: NDArray[np.float64] = 255.0 * np.clip(light, 0.0, 1.0) ** (1 / 2.2) + 0.5
    return encoded.astype(np.uint8)


class _Buffers(NamedTuple):
    """The device buffers of a render.

    Attributes:
        camera: the (CAMERA_FLOATS,) float32 of :func:`camera`.
        primary: a slice's camera rays and their hits (:func:`_ray_buffers`).
        secondary: its secondary rays and their hits (``primary`` when there are none).
        rgb: the picture, (height, width, 3) uint8.
        albedo: the camera rays' hit colours, (slice, 3) uint8 sRGB (a DAG with
            colours; else ``None``).
    """

    camera: Any
    primary: list[Any]
    secondary: list[Any]
    rgb: Any
    albedo: Any = None


def _ray_buffers(count: int) -> list[Any]:
    """Device buffers of ``count`` rays and their hits: origins and directions ((count, 3)
    float32), t_max ((count,) float32), t ((count,) float32), voxel ((count, 3) int32)
    and axis ((count,) int8)."""
    dev = get_context()
    return [
        cl.Buffer(dev.context, cl.mem_flags.READ_WRITE, size=s * count)
        for s in (12, 12, 4, 4, 12, 1)
    ]


def _render_buffers(
    cam: NDArray[np.float32], per_slice: int, k: int, pixels: int, *, colors: bool = False
) -> _Buffers:
    """The buffers of a render of ``pixels`` pixels, ``per_slice`` a slice, with ``k``
    secondary rays a pixel (and the albedo of a DAG with ``colors``); the camera rays'
    t_max is infinite."""
    dev = get_context()
    mf = cl.mem_flags
    b_cam = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=cam)
    primary = _ray_buffers(per_slice)
    cl.enqueue_fill_buffer(dev.queue, primary[2], np.full(1, np.inf, np.float32), 0, 4 * per_slice)
    secondary = _ray_buffers(per_slice * k) if k else primary  # (unused without any)
    albedo = cl.Buffer(dev.context, mf.READ_WRITE, size=3 * per_slice) if colors else None
    return _Buffers(
        b_cam, primary, secondary, cl.Buffer(dev.context, mf.WRITE_ONLY, size=3 * pixels), albedo
    )


class _Passes:
    """The kernels of a picture of ``d_dag``, ``width`` x ``height`` pixels, with
    ``shadows`` (0 or 1) shadow rays and ``ao`` ambient-occlusion rays a pixel. A DAG
    with colours traces its camera rays with them and shades with them as albedo
    (``-DTRACE_COLORS``); its secondary rays go without."""

    def __init__(self, d_dag: trace.DeviceDag, width: int, height: int, shadows: int, ao: int):
        self.d_dag = d_dag
        self.primary, self.secondary, self.shade, self.simd = (
            trace.get_kernel(name, d_dag.build_options, d_dag.program)
            for name in ("render_primary", "render_secondary", "render_shade", "trace_rays_simd")
        )
        self.camera_simd = self.simd
        if d_dag.has_colors:
            self.shade, self.camera_simd = (
                trace.get_kernel(name, d_dag.color_options(), d_dag.program)
                for name in ("render_shade", "trace_rays_simd")
            )
        self.width, self.height = np.int32(width), np.int32(height)
        self.shadows, self.ao = np.int32(shadows), np.int32(ao)
        self.k = shadows + ao

    def render_slice(self, b: _Buffers, first: int, count: int) -> None:
        """Enqueue the three passes over pixels ``first .. first + count - 1``."""
        f, c = np.int32(first), np.int32(count)
        self.enqueue_primary(b, f, c)
        trace.enqueue_simd(
            self.camera_simd, self.d_dag, count, b.primary[:3], b.primary[3:], colors=b.albedo
        )
        if self.k:
            self.enqueue_secondary(b, f, c)
            trace.enqueue_simd(
                self.simd, self.d_dag, count * self.k, b.secondary[:3], b.secondary[3:]
            )
        self.enqueue_shade(b, f, c)

    def enqueue_primary(self, b: _Buffers, first: np.int32, count: np.int32) -> None:
        """``render_primary``: the camera rays of pixels ``first ..`` (``count`` of them)
        into ``b.primary``'s origins and directions, grid coordinates."""
        self.primary.set_args(
            self.width, self.height, first, count, b.camera, b.primary[0], b.primary[1]
        )
        cl.enqueue_nd_range_kernel(get_context().queue, self.primary, (int(count),), None)

    def enqueue_secondary(self, b: _Buffers, first: np.int32, count: np.int32) -> None:
        """``render_secondary``: from the camera rays' hits (t, voxel, axis of
        ``b.primary``) the ``k`` secondary rays of each pixel into ``b.secondary``'s
        origins, directions and t_max (grid coordinates; a zero direction where there is
        nothing to cast)."""
        self.secondary.set_args(
            np.int32(self.d_dag.depth), self.width, self.height, first, count, b.camera,
            self.shadows, self.ao, *b.primary[3:], *b.secondary[:3],
        )  # fmt: skip
        cl.enqueue_nd_range_kernel(get_context().queue, self.secondary, (int(count),), None)

    def enqueue_shade(self, b: _Buffers, first: np.int32, count: np.int32) -> None:
        """``render_shade``: the colours of pixels ``first ..`` from the camera rays' t
        and axis and the secondary rays' t, into ``b.rgb`` (3 bytes a pixel)."""
        self.shade.set_args(
            self.width, self.height, first, count, b.camera, self.shadows, self.ao,
            b.primary[3], b.primary[5], b.secondary[3], b.rgb,
            *(() if b.albedo is None else (b.albedo,)),
        )  # fmt: skip
        cl.enqueue_nd_range_kernel(get_context().queue, self.shade, (int(count),), None)


def png_bytes(rgb: NDArray[np.uint8]) -> bytes:
    """A PNG (8-bit RGB, no filtering, zlib level 6) of a (height, width, 3) uint8 image."""
    height, width, channels = rgb.shape
    if channels != 3:
        raise ValueError(f"expected 3 channels, not {channels}")
    rows = np.concatenate(
        [np.zeros((height, 1), dtype=np.uint8), np.ascontiguousarray(rgb).reshape(height, -1)],
        axis=1,
    )

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def render_png(dag: trace.DagSource | trace.DeviceDag, view: View | None = None) -> bytes:
    """Render a DAG to PNG bytes from ``view`` (default: :class:`View`'s defaults; see
    :func:`render_rgb`)."""
    v = View() if view is None else view
    rgb = render_rgb(
        dag, v.width, v.height, v.azimuth, v.elevation, v.fov, v.shadows, v.ao,
        v.samples, v.framing,
    )  # fmt: skip
    return png_bytes(rgb)
