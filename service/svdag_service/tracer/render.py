"""Pictures of a DAG, rendered by the OpenCL tracer (``opencl/svdag_opencl/trace.cl``).

A camera orbits the grid's centre, looking at it, far enough for the grid's
bounding sphere to fit the vertical field of view. ``y`` is up: azimuth turns about
the ``y`` axis (0 looks from ``+z`` towards ``-z``), elevation lifts the camera
towards ``+y``. Faces are shaded by their normal (a tint per axis and Lambert
lighting from a directional light above the viewer's left shoulder); optional hard
shadows (one secondary ray per lit pixel) and ambient occlusion (``ao`` rays per
pixel, cosine distributed, of length 1/32 of the grid and at least 8 voxels). The
PNG is written with zlib alone.
"""

from __future__ import annotations

import math
import struct
import zlib
from typing import Any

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
from svdag_service.tracer import tracing as trace
from svdag_service.tracer.view import (
    DEFAULT_AZIMUTH,
    DEFAULT_ELEVATION,
    DEFAULT_FOV,
    DEFAULT_HEIGHT,
    DEFAULT_WIDTH,
    validate,
)

SLICE_RAYS = 1 << 20  # rays of one slice of a picture (camera and secondary rays)


def camera(
    grid: Grid, width: int, height: int, azimuth: float, elevation: float, fov: float
) -> NDArray[np.float32]:
    """The render kernels' camera, grid coordinates (see render.h).

    Returns:
        (CAMERA_FLOATS,) float32, at the offsets ``CAMERA_*`` of
        :mod:`svdag_opencl.constants`: eye (3), forward (3, unit), right (3) and up (3)
        scaled to the half-width and half-height of the image plane at distance 1, light
        (3, unit, towards the light), ambient-occlusion ray length (voxels).
    """
    n = float(grid.size)
    centre = np.full(3, n / 2)
    half_fov = math.radians(fov) / 2
    distance = (math.sqrt(3.0) / 2 * n) / math.sin(half_fov) * 1.02
    az, el = math.radians(azimuth), math.radians(elevation)
    back = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    eye = centre + distance * back
    forward = -back
    world_up = np.array([0.0, 1.0, 0.0])
    if abs(math.cos(el)) < 1e-9:  # straight above or below: turn the view by azimuth
        world_up = np.array([-math.sin(az), 0.0, -math.cos(az)]) * math.copysign(1.0, elevation)
    right = np.cross(forward, world_up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    tan = math.tan(half_fov)
    light = -0.35 * right + 0.75 * up - 0.55 * forward
    light /= np.linalg.norm(light)
    cam = np.empty(CAMERA_FLOATS, dtype=np.float32)
    cam[CAMERA_EYE : CAMERA_EYE + 3] = eye
    cam[CAMERA_FORWARD : CAMERA_FORWARD + 3] = forward
    cam[CAMERA_RIGHT : CAMERA_RIGHT + 3] = right * tan * width / height
    cam[CAMERA_UP : CAMERA_UP + 3] = up * tan
    cam[CAMERA_LIGHT : CAMERA_LIGHT + 3] = light
    cam[CAMERA_AO_RADIUS] = max(8.0, n / 32)
    return cam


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
) -> NDArray[np.uint8]:
    """Render a DAG: (height, width, 3) uint8 RGB, rows top to bottom.

    Args: see :func:`validate`; ``shadows`` casts a shadow ray from each lit hit.

    The picture is traced a slice of pixels at a time, each slice in three passes
    (``render_primary``, ``render_secondary``, ``render_shade`` of trace.cl) whose
    rays go through ``trace_rays_simd``; a slice holds at most :data:`SLICE_RAYS`
    rays.
    """
    validate(width, height, azimuth, elevation, fov, ao)
    d_dag = trace.load_dag(dag)
    dev = get_context()
    primary, secondary, shade, simd = (
        trace.get_kernel(name, d_dag.build_options)
        for name in ("render_primary", "render_secondary", "render_shade", "trace_rays_simd")
    )
    cam = camera(d_dag.grid, width, height, azimuth, elevation, fov)
    k = int(shadows) + ao  # secondary rays per pixel
    pixels = width * height
    per_slice = min(pixels, max(1, SLICE_RAYS // (1 + k)))
    mf = cl.mem_flags

    def rays(count: int) -> list[Any]:
        """Buffers of ``count`` rays and their hits: o, d, t_max, t, voxel, axis."""
        return [
            cl.Buffer(dev.context, mf.READ_WRITE, size=s * count) for s in (12, 12, 4, 4, 12, 1)
        ]

    b_cam = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=cam)
    first_rays = rays(per_slice)
    cl.enqueue_fill_buffer(
        dev.queue, first_rays[2], np.full(1, np.inf, np.float32), 0, 4 * per_slice
    )
    second_rays = rays(per_slice * k) if k else first_rays  # (unused without any)
    b_rgb = cl.Buffer(dev.context, mf.WRITE_ONLY, size=3 * pixels)
    w, h, sh, ao32 = np.int32(width), np.int32(height), np.int32(k - ao), np.int32(ao)
    for first in range(0, pixels, per_slice):
        count = min(per_slice, pixels - first)
        f, c = np.int32(first), np.int32(count)
        primary.set_args(w, h, f, c, b_cam, first_rays[0], first_rays[1])
        cl.enqueue_nd_range_kernel(dev.queue, primary, (count,), None)
        trace.enqueue_simd(simd, d_dag, count, first_rays[:3], first_rays[3:])
        if k:
            secondary.set_args(
                np.int32(d_dag.depth),
                w,
                h,
                f,
                c,
                b_cam,
                sh,
                ao32,
                *first_rays[3:],
                *second_rays[:3],
            )
            cl.enqueue_nd_range_kernel(dev.queue, secondary, (count,), None)
            trace.enqueue_simd(simd, d_dag, count * k, second_rays[:3], second_rays[3:])
        shade.set_args(
            w, h, f, c, b_cam, sh, ao32, first_rays[3], first_rays[5], second_rays[3], b_rgb
        )
        cl.enqueue_nd_range_kernel(dev.queue, shade, (count,), None)
    out = np.empty((height, width, 3), dtype=np.uint8)
    cl.enqueue_copy(dev.queue, out, b_rgb)
    dev.queue.finish()
    return out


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


def render_png(
    dag: trace.DagSource | trace.DeviceDag,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    azimuth: float = DEFAULT_AZIMUTH,
    elevation: float = DEFAULT_ELEVATION,
    fov: float = DEFAULT_FOV,
    shadows: bool = True,
    ao: int = 0,
) -> bytes:
    """Render a DAG to PNG bytes (see :func:`render_rgb`).

    Raises:
        ValueError: a bad size or angle (the endpoint answers 422).
    """
    return png_bytes(render_rgb(dag, width, height, azimuth, elevation, fov, shadows, ao))
