"""Ray tracing through a ``.svdag`` on OpenCL (``opencl/svdag_opencl/trace.cl``).

The DAG goes to the device first (:func:`~svdag_service.tracer.layout.load_dag`, in
the device layout of :mod:`svdag_service.tracer.layout`; re-exported here with the
rest of a DAG handle's API, as the tracing calls take and return them).

Coordinates: rays are given in *mesh coordinates* (those of the uploaded mesh,
the file's ``grid.origin`` / ``grid.voxel_size``). They are mapped on the host,
in double precision, to *grid coordinates*, where voxel ``(i, j, k)`` is the
closed box ``[i, i+1] x [j, j+1] x [k, k+1]`` and the grid is ``[0, N]^3``,
``N = 2^depth``: ``g = (o - origin) / voxel_size`` and ``d / voxel_size``, so
that the ray parameter ``t`` is the same in both; then rounded to float32 for
the kernel.

A ray's result is the smallest ``t >= 0`` at which it is inside a set voxel
(``0`` when its origin is inside one), that voxel and the axis of the face it
entered through; ``t = inf``, voxel ``(-1, -1, -1)`` for a miss, including a
first hit beyond ``t_max``.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import pyopencl as cl
from numpy.typing import ArrayLike, NDArray
from svdag_opencl.device import get_context

from svdag.grid import Grid
from svdag_service.tracer.layout import (
    DagSource,
    DeviceDag,
    cached_payloads,
    clear_cache,
    load_dag,
)

__all__ = [
    "CHUNK_RAYS",
    "ITEMS_PER_UNIT",
    "KERNELS",
    "MIN_RAYS_PER_ITEM",
    "RAYS_PER_ITEM",
    "DagSource",
    "DeviceDag",
    "Hits",
    "box_args",
    "cached_payloads",
    "clear_cache",
    "color_args",
    "enqueue_scalar",
    "enqueue_simd",
    "get_kernel",
    "load_dag",
    "rays_per_item",
    "trace",
    "trace_grid",
    "trace_rays",
]

CHUNK_RAYS = 1 << 22  # rays per kernel launch (bounds the device buffers)
# Rays per work-item of trace_rays_simd (2 x 16 lanes refilled, ~11 KiB of private
# state): at most RAYS_PER_ITEM (fewer lanes idle at the ends), at least
# MIN_RAYS_PER_ITEM, so that each compute unit gets ITEMS_PER_UNIT work-items. One
# work-item a work-group: under PoCL's CPU driver larger ones ran slower (4-14 %).
RAYS_PER_ITEM = 4096
MIN_RAYS_PER_ITEM = 256
ITEMS_PER_UNIT = 8
KERNELS = ("simd", "scalar")


class Hits(NamedTuple):
    """Results of tracing ``n`` rays.

    Attributes:
        t: (n,) float32, the ray parameter of the first hit (entry of the hit voxel's
            box; 0 when the origin is inside it); ``inf`` for a miss.
        voxel: (n, 3) int32, ``(i, j, k)`` of the hit voxel, ``-1`` for a miss.
        axis: (n,) int8, axis (0, 1, 2) of the voxel face the ray entered through
            (the face's normal is ``-sign(direction[axis])`` along it); ``-1`` when the
            origin is inside the hit voxel, and for a miss.
        color: (n, 3) uint8, the hit voxel's 8-bit sRGB colour (0 for a miss), when
            the rays were traced with colours; else ``None``.
    """

    t: NDArray[np.float32]
    voxel: NDArray[np.int32]
    axis: NDArray[np.int8]
    color: NDArray[np.uint8] | None = None


_kernels = threading.local()  # this thread's kernel objects, by (name, options)


def get_kernel(name: str, options: tuple[str, ...] = (), program: str = "trace") -> Any:
    """The kernel ``name`` of ``<program>.cl`` (a DAG's :attr:`DeviceDag.program`) built
    with ``options``: one object per thread (a kernel's arguments are state, so threads
    must not share it), kept for the thread's next calls (creating one costs about half
    a millisecond)."""
    cache: dict[tuple[str, tuple[str, ...], str], Any] | None = getattr(_kernels, "cache", None)
    if cache is None:
        cache = _kernels.cache = {}
    kern = cache.get((name, options, program))
    if kern is None:
        kern = cl.Kernel(get_context().program(program, options), name)
        cache[(name, options, program)] = kern
    return kern


class _HostRays(NamedTuple):
    """Rays as the kernels take them, in host memory.

    Attributes:
        origins, directions: (n, 3) float32, C-contiguous, grid coordinates.
        t_max: (n,) float32 (``each``), or (1,) for every ray.
        each: whether ``t_max`` holds one value a ray (the kernels' ``t_max_step``).
    """

    origins: NDArray[np.float32]
    directions: NDArray[np.float32]
    t_max: NDArray[np.float32]
    each: bool


def _host_rays(origins: ArrayLike, directions: ArrayLike, t_max: ArrayLike) -> _HostRays:
    """The kernels' float32 arrays of rays given as in :func:`trace_grid`.

    Raises:
        ValueError: origins and directions of different shapes.
    """
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float32).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(directions, dtype=np.float32).reshape(-1, 3))
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
    # (A zero direction is a miss: the kernels see to it.)
    limit = np.asarray(t_max, dtype=np.float32)
    each = limit.ndim > 0  # one t_max for all (the kernels' t_max_step 0), or one a ray
    n = o.shape[0]
    tm = np.ascontiguousarray(np.broadcast_to(limit, (n,))) if each else limit.reshape(1)
    return _HostRays(o, d, tm, each)


def trace_grid(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
    *,
    kernel: str = "simd",
    options: tuple[str, ...] = (),
    colors: bool = False,
) -> Hits:
    """Trace rays given in grid coordinates (voxels; the grid is ``[0, 2^depth]^3``).

    Args:
        dag: the DAG (see :func:`load_dag`).
        origins: (n, 3) ray origins, grid coordinates (used as float32).
        directions: (n, 3) ray directions, voxels per unit of ``t`` (float32); need not be
            normalized; zero components are fine (a zero vector is a miss).
        t_max: scalar or (n,): hits with ``t > t_max`` count as misses.
        kernel: ``"simd"`` (``trace_rays_simd``, 16 rays per work-item, the fast one) or
            ``"scalar"`` (``trace_rays``, one ray per work-item); same results bit for bit.
        options: extra OpenCL build options (``("-DTRACE_NO_GATHER",)`` takes the
            portable path of ``trace_rays_simd`` on AVX-512 machines too).
        colors: also return each hit voxel's colour (:attr:`Hits.color`), found by the
            kernel (``-DTRACE_COLORS``); the DAG must have colours.

    Returns:
        The :class:`Hits` of the ``n`` rays.

    Raises:
        ValueError: an unknown kernel, or ``colors`` for a DAG without colours.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, not {kernel!r}")
    d_dag = load_dag(dag)
    build = d_dag.color_options() if colors else d_dag.build_options
    rays = _host_rays(origins, directions, t_max)
    n = rays.origins.shape[0]
    hits = Hits(
        np.empty(n, dtype=np.float32),
        np.empty((n, 3), dtype=np.int32),
        np.empty(n, dtype=np.int8),
        np.zeros((n, 3), dtype=np.uint8) if colors else None,
    )
    if n == 0:
        return hits
    name = "trace_rays_simd" if kernel == "simd" else "trace_rays"
    k = get_kernel(name, (*build, *options), d_dag.program)
    for start in range(0, n, CHUNK_RAYS):
        _trace_chunk(k, kernel, d_dag, rays, hits, start, min(n, start + CHUNK_RAYS))
    get_context().queue.finish()
    return hits


def _trace_chunk(
    k: Any, kernel: str, d_dag: DeviceDag, rays: _HostRays, hits: Hits, start: int, stop: int
) -> None:
    """Enqueue ``kernel`` (``k``, ``"simd"`` or ``"scalar"``) on rays ``start .. stop - 1``,
    writing into ``hits``' rows ``start .. stop - 1`` (visible once the queue finishes).

    The device works in the host arrays themselves (a CPU device: no copies); mapping the
    outputs after the kernel makes its writes visible wherever that is not so.
    """
    dev = get_context()
    mf = cl.mem_flags
    ins, outs = mf.READ_ONLY | mf.USE_HOST_PTR, mf.WRITE_ONLY | mf.USE_HOST_PTR
    t_max = rays.t_max[start:stop] if rays.each else rays.t_max
    b_in = [
        cl.Buffer(dev.context, ins, hostbuf=a)
        for a in (rays.origins[start:stop], rays.directions[start:stop], t_max)
    ]
    host_out: list[NDArray[Any]] = [a[start:stop] for a in hits if a is not None]
    b_out = [cl.Buffer(dev.context, outs, hostbuf=a) for a in host_out]
    enqueue = enqueue_simd if kernel == "simd" else enqueue_scalar
    color = b_out[3] if hits.color is not None else None
    enqueue(k, d_dag, stop - start, b_in, b_out[:3], t_max_each=rays.each, colors=color)
    for buf, a in zip(b_out, host_out, strict=True):
        mapped, _ = cl.enqueue_map_buffer(dev.queue, buf, cl.map_flags.READ, 0, a.shape, a.dtype)
        mapped.base.release(dev.queue)


def box_args(d_dag: DeviceDag) -> tuple[NDArray[Any], NDArray[Any]]:
    """The kernels' ``box_lo`` and ``box_hi`` arguments (``int4``) of a DAG's box."""
    lo, hi = d_dag.box
    return np.array([*lo, 0], dtype=np.int32), np.array([*hi, 0], dtype=np.int32)


def enqueue_simd(
    kernel: Any,
    d_dag: DeviceDag,
    count: int,
    rays: Sequence[Any],
    hits: Sequence[Any],
    *,
    t_max_each: bool = True,
    colors: Any = None,
) -> None:
    """Enqueue ``trace_rays_simd`` (``kernel``, of ``d_dag``'s program) on device buffers.

    Args:
        count: the number of rays.
        rays: buffers of the origins and directions ((count, 3) float32, grid
            coordinates) and of t_max ((count,) float32, or (1,) for every ray when not
            ``t_max_each``).
        hits: buffers for t, voxel and axis ((count,) float32, (count, 3) int32,
            (count,) int8: as :class:`Hits`).
        colors: a buffer for the hits' colours ((count, 3) uint8, written for hits
            only), for a kernel built with :meth:`DeviceDag.color_options`; ``None``
            for one without.
    """
    dev = get_context()
    per_item = rays_per_item(count, int(dev.device.max_compute_units))
    kernel.set_args(
        d_dag.words,
        np.int32(d_dag.depth),
        *box_args(d_dag),
        *rays,
        np.int32(t_max_each),
        np.int32(count),
        np.int32(per_item),
        *hits,
        *color_args(d_dag, colors),
    )
    cl.enqueue_nd_range_kernel(dev.queue, kernel, (-(-count // per_item),), (1,))


def enqueue_scalar(
    kernel: Any,
    d_dag: DeviceDag,
    count: int,
    rays: Sequence[Any],
    hits: Sequence[Any],
    *,
    t_max_each: bool = True,
    colors: Any = None,
) -> None:
    """Enqueue ``trace_rays`` (``kernel``, of ``d_dag``'s program: one ray a work-item, in
    work-groups of 64) on device buffers; arguments as :func:`enqueue_simd`."""
    kernel.set_args(
        d_dag.words,
        np.int32(d_dag.depth),
        *box_args(d_dag),
        *rays,
        np.int32(t_max_each),
        np.int32(count),
        *hits,
        *color_args(d_dag, colors),
    )
    cl.enqueue_nd_range_kernel(get_context().queue, kernel, (-(-count // 64) * 64,), (64,))


def color_args(d_dag: DeviceDag, out: Any) -> tuple[Any, ...]:
    """The colour tracers' last arguments (``COLOR_PARAMS`` of colors.h) writing into the
    buffer ``out`` ((count, 3) uint8); none when ``out`` is ``None``.

    Raises:
        ValueError: ``out`` given for a DAG without colours.
    """
    if out is None:
        return ()
    c = d_dag.colors
    if c is None:
        raise ValueError("this DAG has no colours")
    return (c.prefixes, c.prefix64, np.int32(c.wide_levels), c.stream, out)


def rays_per_item(count: int, units: int) -> int:
    """Rays per work-item of ``trace_rays_simd`` for ``count`` rays on ``units`` compute
    units (see :data:`RAYS_PER_ITEM`)."""
    share = -(-count // (ITEMS_PER_UNIT * max(units, 1)))
    return max(MIN_RAYS_PER_ITEM, min(RAYS_PER_ITEM, share))


def trace(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
    *,
    colors: bool = False,
) -> Hits:
    """Trace rays given in mesh coordinates.

    Rays float32 cannot carry as given (an origin more than ``FAR_VOXELS`` from the grid,
    a direction of under ``2^-30`` or over ``2^30`` voxels per unit of ``t``) are first
    moved, in float64, to where they enter the grid, with their direction scaled to a
    largest component of 1; ``t`` is converted back. So a far or a tiny ray hits the
    voxel a float64 tracer would, not one that float32 rounding made up.

    Args:
        dag: the DAG (see :func:`load_dag`).
        origins: (n, 3) ray origins, mesh coordinates.
        directions: (n, 3) ray directions, mesh units per unit of ``t`` (need not be
            normalized; zero components are fine).
        t_max: scalar or (n,), in units of ``t``: hits with ``t > t_max`` are misses.
        colors: also return the hit voxels' colours (see :func:`trace_grid`).

    Returns:
        The :class:`Hits`; ``t`` is in the same units as ``t_max`` (the hit point is
        ``origin + t * direction``).

    Raises:
        ValueError: a ray whose first hit lies beyond float32's range of ``t`` (its
            direction so small that the hit is more than 3.4e38 of them away);
            ``colors`` for a DAG without colours.
    """
    d_dag = load_dag(dag)
    g_o, g_d = d_dag.grid.to_grid(origins, directions)
    o64, d64 = _grid_rays64(d_dag.grid, origins, directions)
    odd = _needs_reframe(o64, d64)
    if not odd.any():
        return trace_grid(d_dag, g_o, g_d, t_max, colors=colors)
    limit = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (g_o.shape[0],)).copy()
    start, scale, g_o[odd], g_d[odd], limit[odd] = _reframe(
        o64[odd], d64[odd], limit[odd], float(2**d_dag.depth)
    )
    hits = trace_grid(d_dag, g_o, g_d, limit, colors=colors)
    t = hits.t.astype(np.float64)
    t[odd] = (start + t[odd]) / scale
    beyond = np.isfinite(t) & (t > np.finfo(np.float32).max)
    if beyond.any():
        raise ValueError(
            f"ray {int(np.argmax(beyond))} hits at t = {t[beyond][0]:.3g}, beyond float32's "
            "range (3.4e38): scale its direction up"
        )
    return Hits(t.astype(np.float32), hits.voxel, hits.axis, hits.color)


FAR_VOXELS = 2.0**22  # float32 places an origin this far to within a quarter voxel
_SCALE_RANGE = (2.0**-30, 2.0**30)


def _grid_rays64(
    grid: Grid, origins: ArrayLike, directions: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rays in grid coordinates (voxels), float64: (n, 3) origins and directions."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    return (o - np.asarray(grid.origin)) / grid.voxel_size, d / grid.voxel_size


def _needs_reframe(o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(n,) whether a ray is too far or its direction too small or large for float32."""
    size = np.abs(d).max(axis=1)
    low, high = _SCALE_RANGE
    far = np.abs(o).max(axis=1) > FAR_VOXELS
    odd: NDArray[np.bool_] = (far | (size < low) | (size > high)) & (size > 0)
    return odd


def _reframe(
    o: NDArray[np.float64], d: NDArray[np.float64], t_max: NDArray[np.float64], side: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], Any, Any, NDArray[np.float64]]:
    """Rays moved to where they enter the grid ``[0, side]^3``, directions scaled to a
    largest component of 1: ``(start, scale, origins, directions, t_max)``, where a hit
    at ``t'`` of the new ray is at ``(start + t') / scale`` of the old one. A ray that
    misses the grid keeps its origin and gets a ``t_max`` below 0 (a miss).

    """
    scale = np.abs(d).max(axis=1)
    unit = d / scale[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        near = np.where(unit != 0, (np.where(unit > 0, 0.0, side) - o) / unit, -np.inf)
        far = np.where(unit != 0, (np.where(unit > 0, side, 0.0) - o) / unit, np.inf)
        beside = (unit == 0) & ((o < 0) | (o > side))  # parallel to a slab it is not in
    enter = np.maximum(near.max(axis=1), 0.0)
    leave = np.where(beside.any(axis=1), -np.inf, far.min(axis=1))
    hits = enter <= leave
    moved = np.where(hits[:, None], o + enter[:, None] * unit, o)
    start = np.where(hits, enter, 0.0)
    limit = np.where(hits, t_max * scale - start, -1.0)
    return start, scale, moved.astype(np.float32), (unit + 0.0).astype(np.float32), limit


def trace_rays(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """First hits of rays in mesh coordinates: ``(t (n,) float32, voxel (n, 3) int32)``.

    The same as :func:`trace` without the face axis.
    """
    hits = trace(dag, origins, directions, t_max)
    return hits.t, hits.voxel
