"""A plain dense-grid ray caster (Amanatides & Woo 1987) in float64 numpy: the tracer's reference.

It knows nothing of DAGs: it walks a boolean ``(N, N, N)`` grid voxel by voxel.
Voxel ``(i, j, k)`` is the closed box ``[i, i+1] x [j, j+1] x [k, k+1]``. The
first hit of a ray ``o + t d`` is the entry ``t`` of the first set voxel the ray
passes through (``t >= 0``; 0 when ``o`` is inside it), limited to ``t <= t_max``.

Alongside every answer it flags the rays whose answer hangs on a tie: rays that
pass within ``eps`` voxels of a voxel edge or corner on their way, start within
``eps`` of a face, graze the grid, or reach their hit near ``t_max``. Another
correct tracer may answer those differently (the other voxel of a tie, or a miss
for a graze); on every other ray the answer is unique.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def dense_grid(ijk: NDArray[np.integer], depth: int) -> NDArray[np.bool_]:
    """(N, N, N) bool grid with the given (n, 3) voxels set."""
    n = 1 << depth
    grid = np.zeros((n, n, n), dtype=bool)
    v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    grid[v[:, 0], v[:, 1], v[:, 2]] = True
    return grid


def dda(
    grid: NDArray[np.bool_],
    origins: NDArray[np.floating],
    directions: NDArray[np.floating],
    t_max: float | NDArray[np.floating] = np.inf,
    eps: float = 1e-4,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """First hits of rays in grid coordinates.

    Args:
        grid: (N, N, N) bool, the set voxels.
        origins, directions: (n, 3), grid coordinates (computed in float64).
        t_max: scalar or (n,).
        eps: distance, in voxels, under which two crossings count as a tie.

    Returns:
        t: (n,) float64, ``inf`` for a miss.
        voxel: (n, 3) int64, ``-1`` for a miss.
        tie: (n,) bool, rays whose answer is not unique under ``eps`` perturbations.
    """
    n_side = grid.shape[0]
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    m = o.shape[0]
    tmax = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (m,))
    speed = np.linalg.norm(d, axis=1)  # voxels per unit of t
    with np.errstate(divide="ignore", invalid="ignore"):
        # Slabs. A zero component: inside the slab for every t, or never.
        ta = (0.0 - o) / d
        tb = (n_side - o) / d
        lo = np.minimum(ta, tb)
        hi = np.maximum(ta, tb)
        zero = d == 0
        inside = (o >= 0) & (o <= n_side)
        lo = np.where(zero, np.where(inside, -np.inf, np.inf), lo)
        hi = np.where(zero, np.where(inside, np.inf, -np.inf), hi)
    t_enter = lo.max(axis=1)
    t_leave = hi.min(axis=1)
    t0 = np.maximum(t_enter, 0.0)
    t1 = np.minimum(t_leave, tmax)
    active = t0 <= t1
    with np.errstate(invalid="ignore"):
        tie = active & (np.abs(t_leave - t0) * speed < eps)  # grazes the grid
        tie |= active & (np.abs(tmax - t0) * speed < eps)  # enters it near t_max

    t_hit = np.full(m, np.inf)
    v_hit = np.full((m, 3), -1, dtype=np.int64)
    step = np.where(d > 0, 1, np.where(d < 0, -1, 0))

    # The voxel entered at t0: the one on the ray's side of each boundary it is on.
    p = o + np.where(np.isfinite(t0), t0, 0.0)[:, None] * d
    cell = np.where(d < 0, np.ceil(p) - 1, np.floor(p))
    cell = np.clip(cell, 0, n_side - 1).astype(np.int64)
    entry_axis = np.argmax(lo, axis=1)
    near_face = np.abs(p - np.round(p)) < eps
    from_outside = t_enter >= 0
    near_face[from_outside, entry_axis[from_outside]] = False
    tie |= active & near_face.any(axis=1)

    t_cur = t0.copy()
    idx = np.flatnonzero(active)
    for _ in range(3 * n_side + 3):
        if idx.size == 0:
            break
        c = cell[idx]
        is_set = grid[c[:, 0], c[:, 1], c[:, 2]]
        hit = idx[is_set]
        t_hit[hit] = t_cur[hit]
        v_hit[hit] = cell[hit]
        idx = idx[~is_set]
        if idx.size == 0:
            break
        c = cell[idx]
        dd = d[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(dd > 0, c + 1, c).astype(np.float64)
            t_next = np.where(dd != 0, (bound - o[idx]) / dd, np.inf)
        order = np.sort(t_next, axis=1)
        axis = np.argmin(t_next, axis=1)
        tn = order[:, 0]
        tie[idx] |= (order[:, 1] - tn) * speed[idx] < eps  # crosses near an edge
        with np.errstate(invalid="ignore"):
            tie[idx] |= np.abs(tn - tmax[idx]) * speed[idx] < eps  # a crossing near t_max
        t_cur[idx] = tn
        rows = np.arange(idx.size)
        c[rows, axis] += step[idx, axis]
        cell[idx] = c
        alive = (tn <= t1[idx]) & np.all((c >= 0) & (c < n_side), axis=1)
        idx = idx[alive]
    else:
        raise AssertionError("the reference walked more voxels than a ray can cross")
    return t_hit, v_hit, tie


def box_gap(
    voxel: NDArray[np.integer], origins: NDArray[np.floating], directions: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Entry ``t`` (clamped at 0) of each ray into the closed box of its voxel, and how far
    (in voxels) the ray misses that box: ``<= 0`` when it passes through it.
    """
    v = np.asarray(voxel, dtype=np.float64)
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (v - o) / d
        tb = (v + 1 - o) / d
        lo = np.where(
            d == 0, np.where((o >= v) & (o <= v + 1), -np.inf, np.inf), np.minimum(ta, tb)
        )
        hi = np.where(
            d == 0, np.where((o >= v) & (o <= v + 1), np.inf, -np.inf), np.maximum(ta, tb)
        )
    enter = np.maximum(lo.max(axis=1), 0.0)
    leave = hi.min(axis=1)
    speed = np.linalg.norm(d, axis=1)
    return enter, (enter - leave) * speed
