"""Independent plain-numpy references for the core tests.

``voxelize_reference``: conservative voxelization by the full 13-axis
triangle/box separating-axis test (Akenine-Möller 2001) in float64, over every
(triangle, voxel) pair of each triangle's bounding box; it reports which voxels
are ties (within ``eps`` voxel of a triangle).

``minimal_dag_counts``: node counts per level of the minimal DAG of a voxel set,
by interning subtrees in Python dictionaries over a dense grid.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def _sat(v: NDArray[np.float64], h: float) -> NDArray[np.bool_]:
    """Triangles ``v`` (m, 3, 3), relative to their box's centre, against a cube of half side h."""
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    ok = np.ones(v.shape[0], dtype=bool)
    # Box face normals: bounding boxes overlap.
    ok &= np.all(v.min(axis=1) <= h, axis=1) & np.all(v.max(axis=1) >= -h, axis=1)
    # Triangle normal: the plane crosses the box.
    f = [v1 - v0, v2 - v1, v0 - v2]
    n = np.cross(f[0], f[1])
    d = np.einsum("ij,ij->i", n, v0)
    ok &= np.abs(d) <= h * np.abs(n).sum(axis=1)
    # Cross products of the box axes with the triangle edges.
    for axis in np.eye(3):
        for edge in f:
            a = np.cross(np.broadcast_to(axis, edge.shape), edge)
            p = np.stack([np.einsum("ij,ij->i", a, w) for w in (v0, v1, v2)], axis=1)
            r = h * np.abs(a).sum(axis=1)
            ok &= (p.min(axis=1) <= r) & (p.max(axis=1) >= -r)
    return ok


def candidate_cells(
    tri: NDArray[np.float64], size: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every (triangle, voxel) pair of a grid ``size`` voxels a side whose voxel lies in the
    triangle's bounding box grown by one voxel: ``(owner (m,), cells (m, 3))``."""
    lo = np.clip(np.floor(tri.min(axis=1)).astype(np.int64) - 1, 0, size - 1)
    hi = np.clip(np.floor(tri.max(axis=1)).astype(np.int64) + 1, 0, size - 1)
    span = np.maximum(hi - lo + 1, 0)
    counts = span.prod(axis=1)
    owner = np.repeat(np.arange(tri.shape[0]), counts)
    rank = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    sx, sy = span[owner, 0], span[owner, 1]
    cells = lo[owner] + np.stack([rank % sx, (rank // sx) % sy, rank // (sx * sy)], axis=1)
    return owner, cells


def voxelize_reference(
    tri: NDArray[np.float64], depth: int, eps: float = 1e-4
) -> tuple[set[tuple[int, int, int]], set[tuple[int, int, int]]]:
    """Voxels set by triangles in grid coordinates (n, 3, 3).

    Returns:
        sure: voxels the triangles cross by more than ``eps`` (must be set).
        maybe: voxels within ``eps`` of a triangle (ties, may be set or not);
            every other voxel must be empty.
    """
    tri = np.asarray(tri, dtype=np.float64)
    owner, cells = candidate_cells(tri, 1 << depth)
    rel = tri[owner] - (cells + 0.5)[:, None, :]
    strict = _sat(rel, 0.5 - eps)
    loose = _sat(rel, 0.5 + eps)
    sure = set(map(tuple, cells[strict].tolist()))
    maybe = set(map(tuple, cells[loose & ~strict].tolist()))
    return sure, maybe - sure


def minimal_dag_counts(ijk: NDArray[np.integer], depth: int) -> list[int]:
    """Node counts per level, root first, of the minimal DAG (4x4x4 leaves) of a voxel set."""
    n = 1 << depth
    dense = np.zeros((n, n, n), dtype=bool)
    if len(ijk):
        dense[tuple(np.asarray(ijk).T)] = True
    blocks = n // 4
    weights = 1 << np.arange(64, dtype=np.uint64)
    # Leaf masks: bit x + 4 y + 16 z of block (X, Y, Z).
    b = dense.reshape(blocks, 4, blocks, 4, blocks, 4).transpose(0, 2, 4, 5, 3, 1)
    masks = (b.reshape(blocks, blocks, blocks, 64).astype(np.uint64) * weights).sum(
        axis=-1, dtype=np.uint64
    )
    tables: list[dict[object, int]] = [{}]
    ids = np.full((blocks,) * 3, -1, dtype=np.int64)
    for idx in zip(*np.nonzero(masks), strict=True):
        key = int(masks[idx])
        ids[idx] = tables[0].setdefault(key, len(tables[0]))
    while ids.shape[0] > 1:
        m = ids.shape[0] // 2
        table: dict[object, int] = {}
        up = np.full((m, m, m), -1, dtype=np.int64)
        for x in range(m):
            for y in range(m):
                for z in range(m):
                    children = tuple(
                        int(ids[2 * x + (c & 1), 2 * y + ((c >> 1) & 1), 2 * z + (c >> 2)])
                        for c in range(8)
                    )
                    if any(k >= 0 for k in children):
                        up[x, y, z] = table.setdefault(children, len(table))
        tables.append(table)
        ids = up
    counts = [len(t) for t in reversed(tables)]
    counts[0] = 1  # the root exists even for an empty grid
    return counts
