"""Ray casts through a DAG: the hierarchical DDA of ``DAG.raycast``, vectorized over rays.

Each step descends every pending ray from the root to the largest empty cube (or set
voxel) holding its current voxel (a ``locate`` function: :func:`svdag._words.locate`
on the payload), then moves it, by ray/box slabs, past that cube. :mod:`svdag._fast`
runs the same steps (the entries too) ray by ray, compiled, with the same
floating-point operations in the same order, so both give the same answers.

May import: numpy, :mod:`svdag.grid`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from svdag.grid import Grid

__all__ = ["Entries", "Hits", "as_points", "cast", "entries", "flat_rays"]

Hits = tuple[NDArray[np.float64], NDArray[np.int64]]
Locate = Callable[[NDArray[np.int64]], NDArray[np.int64]]


class Entries(NamedTuple):
    """Rays in grid coordinates and where they enter the grid.

    Attributes:
        shape: the rays' shape (the broadcast leading shape of origins and directions).
        n: number of rays.
        idx: (m,) indices of the rays that enter within ``t_max``.
        o: (m, 3) float64 their origins, grid coordinates.
        d: (m, 3) float64 their directions, grid units.
        t: (m,) float64 their entry parameter.
        v: (m, 3) int64 the voxel each enters.
    """

    shape: tuple[int, ...]
    n: int
    idx: NDArray[np.intp]
    o: NDArray[np.float64]
    d: NDArray[np.float64]
    t: NDArray[np.float64]
    v: NDArray[np.int64]


def as_points(a: ArrayLike, name: str) -> NDArray[np.float64]:
    """``a`` as float64 of shape (..., 3); ValueError naming ``name`` otherwise."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), not {arr.shape}")
    return arr


def flat_rays(
    origins: ArrayLike, directions: ArrayLike
) -> tuple[tuple[int, ...], NDArray[np.float64], NDArray[np.float64]]:
    """Origins and directions broadcast against each other: the rays' leading shape
    and both as contiguous (n, 3) float64 (mesh coordinates)."""
    o_mesh, d_mesh = np.broadcast_arrays(
        as_points(origins, "origins"), as_points(directions, "directions")
    )
    o = np.ascontiguousarray(o_mesh.reshape(-1, 3))
    d = np.ascontiguousarray(d_mesh.reshape(-1, 3))
    return o_mesh.shape[:-1], o, d


def entries(
    grid: Grid, resolution: int, origins: ArrayLike, directions: ArrayLike, t_max: float
) -> Entries:
    """Rays (mesh coordinates, broadcast against each other) in grid coordinates, and
    those that enter the grid ``[0, resolution)^3`` within ``t_max``."""
    shape, o_mesh, d_mesh = flat_rays(origins, directions)
    o = grid.to_voxel(o_mesh)
    d = d_mesh / grid.voxel_size
    n = float(resolution)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inside = (o >= 0) & (o < n)
        t_lo = np.where(d > 0, -o / d, np.where(d < 0, (n - o) / d, -np.inf))
        t_hi = np.where(d > 0, (n - o) / d, np.where(d < 0, -o / d, np.inf))
        t_lo = np.where((d == 0) & ~inside, np.inf, t_lo)
        t_enter = np.maximum(t_lo.max(axis=1), 0.0)
        ok = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1)
        ok &= (t_enter < t_hi.min(axis=1)) & (t_enter <= t_max)
        idx = np.flatnonzero(ok)
        t = t_enter[idx]
        p = np.where(d[idx] == 0, o[idx], o[idx] + t[:, None] * d[idx])
        v = np.clip(np.floor(p), 0, n - 1).astype(np.int64)
    return Entries(shape, o.shape[0], idx, o[idx], d[idx], t, v)


def cast(locate: Locate, resolution: int, e: Entries, t_max: float) -> Hits:
    """First set voxel along each ray of ``e``.

    Returns:
        t: (n,) float64 entry parameter of the hit voxel, ``inf`` for a miss.
        voxel: (n, 3) int64 hit voxel, -1 for a miss.
    """
    t_out = np.full(e.n, np.inf)
    v_out = np.full((e.n, 3), -1, dtype=np.int64)
    idx, o, d, t, v = e.idx, e.o, e.d, e.t, e.v
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        while idx.size:
            ls = locate(v)
            hit = ls < 0
            t_out[idx[hit]] = t[hit]
            v_out[idx[hit]] = v[hit]
            miss = ~hit
            idx, o, d, t, v, ls = idx[miss], o[miss], d[miss], t[miss], v[miss], ls[miss]
            t, w = leave_cube(o, d, t, v, ls)
            going = np.isfinite(t) & (t <= t_max) & np.all((w >= 0) & (w < resolution), 1)
            idx, o, d, t, v = idx[going], o[going], d[going], t[going], w[going]
    return t_out.reshape(e.shape), v_out.reshape(*e.shape, 3)


def leave_cube(
    o: NDArray[np.float64],
    d: NDArray[np.float64],
    t: NDArray[np.float64],
    v: NDArray[np.int64],
    ls: NDArray[np.int64],
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Move rays past the empty cube of side ``2^ls`` holding voxel ``v``, through its
    exit face: the new ``t`` and the voxel beyond (which may be outside the grid)."""
    side = (1 << ls)[:, None]
    lo = (v >> ls[:, None]) << ls[:, None]
    t_face = np.where(d > 0, (lo + side - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
    axis = np.argmin(t_face, axis=1)
    rows = np.arange(o.shape[0])
    t_next = t_face[rows, axis]
    p = np.where(d == 0, o, o + t_next[:, None] * d)
    w = np.clip(np.floor(p), lo, lo + side - 1).astype(np.int64)
    # Never step back along an axis (rounding near a face could).
    w = np.where(d > 0, np.maximum(w, v), np.where(d < 0, np.minimum(w, v), v))
    step_lo = d[rows, axis] < 0
    w[rows, axis] = np.where(step_lo, lo[rows, axis] - 1, lo[rows, axis] + side[:, 0])
    return np.maximum(t, t_next), w
