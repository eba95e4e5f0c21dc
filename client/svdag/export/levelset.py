"""A DAG's voxels as a narrow band level set: signed distances near their surface.

The voxels' solid is the union of the set voxels' boxes. A voxel's value is the signed
Euclidean distance from its centre to that solid's boundary, negative inside, in voxel
sizes: to the nearest voxel of the other state's box, per axis ``max(|d| - 1/2, 0)``
for an offset ``d`` between centres, so a voxel beside a face is exactly -1/2 inside
and +1/2 outside. Values are kept where ``|value| < half_width`` (the band).

Computed sparsely, 8^3 blocks at a time (:func:`band_blocks`): only the blocks that hold
set voxels of a leaf or the sides of a full subtree, and their 26 neighbours, are looked
at, each with a margin of ``ceil(half_width)`` voxels read from the DAG
(``DAG.contains``), in batches; no grid of the whole DAG is made.

May import: numpy, :mod:`svdag.dag` and this package's modules.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from svdag.dag import DAG
from svdag.export.walk import Piece, walk

__all__ = ["BLOCK", "band_blocks"]

BLOCK = 8
"""A block's side, voxels (an OpenVDB leaf node's)."""
_BATCH = 64
_NEIGHBOURS = np.array(
    [(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], dtype=np.int64
)


def _piece_blocks(dag: DAG, piece: Piece) -> NDArray[np.int64]:
    """(k, 3) keys (minimum voxel / 8) of the blocks where the piece may meet the surface:
    a leaf's block; the blocks on a full subtree's sides."""
    if not piece.full:
        keys: NDArray[np.int64] = piece.origin >> 3
        return keys
    side = max(1, (1 << (dag.depth - piece.level)) // BLOCK)
    a, b = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    square = np.stack([a.ravel(), b.ravel()], axis=1)
    faces = []
    for axis in range(3):
        for at in {0, side - 1}:
            local = np.zeros((square.shape[0], 3), dtype=np.int64)
            local[:, axis] = at
            local[:, (axis + 1) % 3], local[:, (axis + 2) % 3] = square[:, 0], square[:, 1]
            faces.append(local)
    local_keys = _unpacked(np.unique(_packed(np.concatenate(faces))))
    out: NDArray[np.int64] = ((piece.origin >> 3)[:, None, :] + local_keys[None]).reshape(-1, 3)
    return out


def _candidate_blocks(dag: DAG) -> NDArray[np.int64]:
    """(m, 3) block keys that may hold band voxels, sorted, each once."""
    keys = [_packed(_piece_blocks(dag, piece)) for piece in walk(dag.nodes, tiles_from=3)]
    if not keys:
        return np.zeros((0, 3), dtype=np.int64)
    near = _unpacked(np.unique(np.concatenate(keys)))
    around = (near[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)
    return _unpacked(np.unique(_packed(around)))


_SHIFT = np.int64(1 << 20)  # a block key plus one, per axis: -1 .. 2^18 fits 20 bits


def _packed(keys: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n,) one int64 per (n, 3) block key (sorting them sorts by x, y, z)."""
    k = keys + 1
    out: NDArray[np.int64] = (k[:, 0] * _SHIFT + k[:, 1]) * _SHIFT + k[:, 2]
    return out


def _unpacked(packed: NDArray[np.int64]) -> NDArray[np.int64]:
    rest, z = np.divmod(packed, _SHIFT)
    x, y = np.divmod(rest, _SHIFT)
    out: NDArray[np.int64] = np.stack([x, y, z], axis=1) - 1
    return out


def _windows(dag: DAG, keys: NDArray[np.int64], margin: int) -> NDArray[np.bool_]:
    """(b, w, w, w) occupancy, ``w = 8 + 2 margin``, around each block (empty outside the
    grid)."""
    w = BLOCK + 2 * margin
    local = np.indices((w, w, w)).reshape(3, -1).T - margin
    voxels = (keys[:, None, :] * BLOCK + local[None]).reshape(-1, 3)
    n = dag.resolution
    inside = np.all((voxels >= 0) & (voxels < n), axis=1)
    occupied = np.zeros(voxels.shape[0], dtype=bool)
    if inside.any():
        centres = np.asarray(dag.grid.origin) + (voxels[inside] + 0.5) * dag.grid.voxel_size
        occupied[inside] = dag.contains(centres)
    return occupied.reshape(keys.shape[0], w, w, w)


def _offsets(margin: int) -> list[tuple[int, int, int, float]]:
    """Each offset of the window with its distance from a voxel's centre to the box of
    the voxel there (voxel sizes), nearest first; the centre itself left out."""
    out = []
    for x in range(-margin, margin + 1):
        for y in range(-margin, margin + 1):
            for z in range(-margin, margin + 1):
                gaps = [max(abs(d) - 0.5, 0.0) for d in (x, y, z)]
                if (x, y, z) != (0, 0, 0):
                    out.append((x, y, z, math.sqrt(sum(g * g for g in gaps))))
    return sorted(out, key=lambda item: item[3])


def _distances(
    windows: NDArray[np.bool_], margin: int, offsets: list[tuple[int, int, int, float]]
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """(b, 8, 8, 8) unsigned distances (inf beyond the window's reach) and occupancy."""
    m, s = margin, BLOCK
    centre = windows[:, m : m + s, m : m + s, m : m + s]
    best = np.full(centre.shape, np.inf, dtype=np.float32)
    for x, y, z, distance in offsets:
        other = windows[:, m + x : m + x + s, m + y : m + y + s, m + z : m + z + s] != centre
        np.minimum(best, np.where(other, np.float32(distance), np.float32(np.inf)), out=best)
    return best, centre


def band_blocks(
    dag: DAG, half_width: float
) -> Iterator[tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.bool_]]]:
    """The band, block by block (module docstring).

    Args:
        dag: the DAG.
        half_width: the band's half-width, voxel sizes (> 0).

    Yields:
        ``(origins, values, band)``: (b, 3) int64 blocks' minimum voxels, (b, 8, 8, 8)
        float32 signed distances in voxel sizes indexed ``[x][y][z]`` (``±half_width``
        outside the band, by side), and (b, 8, 8, 8) bool, the band's voxels; blocks
        without band voxels are left out.
    """
    margin = max(1, math.ceil(half_width))
    offsets = [o for o in _offsets(margin) if o[3] < half_width]
    keys = _candidate_blocks(dag)
    for start in range(0, keys.shape[0], _BATCH):
        batch = keys[start : start + _BATCH]
        windows = _windows(dag, batch, margin)
        flat = windows.reshape(windows.shape[0], -1)
        mixed = flat.any(axis=1) & ~flat.all(axis=1)  # a uniform window holds no band voxel
        if not mixed.any():
            continue
        batch, windows = batch[mixed], windows[mixed]
        distance, inside = _distances(windows, margin, offsets)
        band = distance < half_width
        keep = band.reshape(band.shape[0], -1).any(axis=1)
        if not keep.any():
            continue
        clipped = np.minimum(distance, np.float32(half_width))
        values = np.where(inside, -clipped, clipped).astype(np.float32)
        yield batch[keep] * BLOCK, values[keep], band[keep]
