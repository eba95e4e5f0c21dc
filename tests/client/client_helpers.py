"""Helpers of the client tests: DAGs of known voxel sets, a dense-grid ray reference."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from svdag import DAG
from svdag_service.builder.reduce import dag_from_voxels


def dag_of(
    dense: NDArray[np.bool_],
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    voxel_size: float = 1.0,
) -> DAG:
    """The DAG of a dense (N, N, N) bool grid indexed [x, y, z], N = 2^D."""
    n = dense.shape[0]
    depth = n.bit_length() - 1
    assert dense.shape == (n, n, n)
    assert 1 << depth == n
    return DAG.from_nodes(
        dag_from_voxels(np.argwhere(dense), depth), origin=origin, voxel_size=voxel_size
    )


def random_grid(rng: np.random.Generator, depth: int, fill: float) -> NDArray[np.bool_]:
    """A random (N, N, N) grid with clustered set voxels (so the DAG has empty cubes)."""
    n = 1 << depth
    coarse = rng.random((max(1, n // 4),) * 3) < 0.5
    block = np.kron(coarse, np.ones((4, 4, 4), dtype=bool))[:n, :n, :n]
    return block & (rng.random((n, n, n)) < fill)


MISS = (-1, -1, -1)
"""The voxel of a miss."""


def dda_reference(
    dense: NDArray[np.bool_],
    origin: NDArray[np.float64],
    direction: NDArray[np.float64],
    t_max: float = math.inf,
    tie_eps: float = 1e-9,
) -> tuple[float, tuple[int, int, int], bool]:
    """Amanatides-Woo voxel walk over a dense grid in voxel coordinates (voxel size 1).

    Returns:
        t: the parameter where the ray enters the first set voxel (inf for a miss).
        voxel: that voxel, (-1, -1, -1) for a miss.
        tie: True when the walk passed within ``tie_eps`` of a voxel edge or corner
            (or started on a voxel face), where two answers are right.
    """
    n = dense.shape[0]
    o = [float(c) for c in origin]
    d = [float(c) for c in direction]
    entry = _grid_entry(o, d, n, tie_eps)
    if entry is None:
        return math.inf, MISS, False
    t0, t1, tie = entry
    if not t0 < t1 or t0 > t_max:
        return math.inf, MISS, tie
    t, voxel, walk_tie = _walk(dense, o, d, t0, t_max, tie_eps)
    return t, voxel, tie or walk_tie


def _grid_entry(
    o: list[float], d: list[float], n: int, tie_eps: float
) -> tuple[float, float, bool] | None:
    """Where the ray enters and leaves the grid box [0, n]^3 (``t0``, ``t1``, maybe empty),
    and whether it enters within ``tie_eps`` of an edge; ``None``: parallel to a face
    and outside its slab."""
    tie = False
    t0, t1 = 0.0, math.inf
    for a in range(3):
        if d[a] == 0.0:
            if not (0.0 <= o[a] < n):
                return None
            continue
        ta, tb = (0.0 - o[a]) / d[a], (n - o[a]) / d[a]
        if ta > tb:
            ta, tb = tb, ta
        if abs(ta - t0) < tie_eps and ta > 0:
            tie = True
        t0, t1 = max(t0, ta), min(t1, tb)
    return t0, t1, tie


def _walk(
    dense: NDArray[np.bool_],
    o: list[float],
    d: list[float],
    t0: float,
    t_max: float,
    tie_eps: float,
) -> tuple[float, tuple[int, int, int], bool]:
    """The voxel walk from ``t0``, where the ray is in the grid: :func:`dda_reference`'s
    answer, with the ties met on the way (a start on a face counts)."""
    n = dense.shape[0]
    p = [o[a] + t0 * d[a] for a in range(3)]
    cell = [min(max(math.floor(p[a]), 0), n - 1) for a in range(3)]
    frac = [p[a] - math.floor(p[a]) for a in range(3)]
    tie = any((t0 == 0.0 or d[a] == 0.0) and min(frac[a], 1 - frac[a]) < tie_eps for a in range(3))
    step, t_next, t_delta = _steps(o, d, cell)
    t = t0
    while True:
        if t > t_max:
            return math.inf, MISS, tie
        if dense[cell[0], cell[1], cell[2]]:
            return t, (cell[0], cell[1], cell[2]), tie
        a = min(range(3), key=lambda i: t_next[i])
        if math.isinf(t_next[a]):
            return math.inf, MISS, tie
        others = [t_next[b] for b in range(3) if b != a and math.isfinite(t_next[b])]
        if any(abs(x - t_next[a]) <= tie_eps * max(1.0, abs(x)) for x in others):
            tie = True
        t = t_next[a]
        cell[a] += step[a]
        if not 0 <= cell[a] < n:
            return math.inf, MISS, tie
        t_next[a] += t_delta[a]


def _steps(
    o: list[float], d: list[float], cell: list[int]
) -> tuple[list[int], list[float], list[float]]:
    """Per axis: the cell step (-1, 0, 1), the ``t`` of the first cell boundary crossed
    and the ``t`` between two crossings (``inf`` where the ray does not move)."""
    step = [0, 0, 0]
    t_next = [math.inf] * 3
    t_delta = [math.inf] * 3
    for a in range(3):
        if d[a] > 0:
            step[a] = 1
            t_next[a] = (cell[a] + 1 - o[a]) / d[a]
            t_delta[a] = 1 / d[a]
        elif d[a] < 0:
            step[a] = -1
            t_next[a] = (cell[a] - o[a]) / d[a]
            t_delta[a] = -1 / d[a]
    return step, t_next, t_delta
