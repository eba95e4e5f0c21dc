"""The DAG's depth-first voxel order: subtree voxel counts and voxel indices.

A DAG with colours keeps one colour per set voxel in *depth-first order*: the order in
which a walk from the root meets the set voxels when it visits each node's children in
increasing child index ``c = dx | dy << 1 | dz << 2`` and each leaf's voxels in
increasing bit ``x + 4 y + 16 z``. A voxel's place in that order (its *index*) is the
number of set voxels before it: the sum, over the nodes on its path, of the subtree
voxel counts of the siblings before the child it goes to, plus the set bits before it
in its leaf. Counts depend on a subtree alone, so the DAG's sharing is untouched.

Everything here is numpy-vectorized over voxels or nodes, never a Python loop per node.

May import: numpy and :mod:`svdag.nodes` only.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag.nodes import DagNodes, InteriorLevel, popcount64

__all__ = ["depth_first_index", "depth_first_key", "sibling_prefix", "subtree_counts"]

_LEAF_BITS = 6  # a leaf's 64 voxels: bits x + 4 y + 16 z


def subtree_counts(dag: DagNodes) -> list[NDArray[np.uint64]]:
    """Set voxels below every node, level by level.

    Returns:
        ``D - 1`` arrays, root first, leaves last: ``counts[L][i]`` (uint64) is the number
        of set voxels in the subtree of node ``i`` of level ``L`` (a leaf: its popcount).
    """
    below = popcount64(dag.leaves).astype(np.uint64)
    counts = [below]
    for lvl in reversed(dag.interior):
        below = _level_counts(lvl, below)
        counts.append(below)
    counts.reverse()
    return counts


def _level_counts(lvl: InteriorLevel, below: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """(n,) uint64: each node's count, the sum of its children's ``below`` counts."""
    first = lvl.first_child()
    per_child = np.cumsum(below[lvl.children], dtype=np.uint64)
    ends = np.concatenate([np.zeros(1, dtype=np.uint64), per_child])
    out: NDArray[np.uint64] = ends[first[1:]] - ends[first[:-1]]
    return out


def sibling_prefix(lvl: InteriorLevel, below: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Per child pointer, the voxels of the node's children before it.

    Args:
        lvl: an interior level.
        below: (n_next,) uint64, the subtree counts of the next level's nodes.

    Returns:
        (len(lvl.children),) uint64: for pointer ``j`` of node ``i`` (``first[i] <= j <
        first[i + 1]``), the sum of ``below`` over pointers ``first[i] .. j - 1``.
    """
    first = lvl.first_child()
    sizes = below[lvl.children]
    exclusive = np.cumsum(sizes, dtype=np.uint64) - sizes
    owner = np.repeat(np.arange(lvl.nodes), np.diff(first))
    out: NDArray[np.uint64] = exclusive - exclusive[first[owner]]
    return out


def depth_first_index(
    dag: DagNodes,
    voxels: NDArray[np.integer[Any]],
    prefixes: list[NDArray[np.uint64]] | None = None,
) -> NDArray[np.int64]:
    """Each voxel's index in the depth-first order, or -1 where it is not set.

    Args:
        dag: the DAG.
        voxels: (m, 3) integer voxel coordinates, each in ``0 .. 2^depth - 1``.
        prefixes: :func:`sibling_prefix` of every interior level (computed when None).

    Returns:
        (m,) int64.
    """
    v = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
    if prefixes is None:
        counts = subtree_counts(dag)
        prefixes = [sibling_prefix(lvl, counts[i + 1]) for i, lvl in enumerate(dag.interior)]
    out = np.full(v.shape[0], -1, dtype=np.int64)
    idx = np.arange(v.shape[0])
    node = np.zeros(v.shape[0], dtype=np.int64)
    base = np.zeros(v.shape[0], dtype=np.uint64)
    for li, lvl in enumerate(dag.interior):
        b = (v[idx] >> (dag.depth - 1 - li)) & 1
        octant = b[:, 0] | (b[:, 1] << 1) | (b[:, 2] << 2)
        mask = lvl.masks[node].astype(np.int64)
        has = ((mask >> octant) & 1).astype(bool)
        idx, node, mask, octant, base = idx[has], node[has], mask[has], octant[has], base[has]
        rank = popcount64(np.asarray(mask & ((1 << octant) - 1), dtype=np.uint64))
        slot = lvl.first_child()[node] + rank
        base = base + prefixes[li][slot]
        node = lvl.children[slot].astype(np.int64)
    if dag.leaves.size == 0:
        return out
    leaf = dag.leaves[node]
    local = v[idx] & 3
    bit = (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
    is_set = ((leaf >> bit) & np.uint64(1)).astype(bool)
    before = popcount64(leaf & ((np.uint64(1) << bit) - np.uint64(1)))
    out[idx[is_set]] = (base + before.astype(np.uint64))[is_set].astype(np.int64)
    return out


def depth_first_key(voxels: NDArray[np.integer[Any]], depth: int) -> NDArray[np.uint64]:
    """A sort key that orders voxels as the depth-first order does.

    The key interleaves the bits of ``voxel >> 2`` from the top level down (x the lowest
    of each triple, as in the child index) and appends the leaf bit ``x + 4 y + 16 z`` of
    ``voxel & 3``. Sorting set voxels by it gives their depth-first order.

    Args:
        voxels: (m, 3) integer voxel coordinates, each in ``0 .. 2^depth - 1``, depth <= 20.
        depth: the grid's depth ``D``.

    Returns:
        (m,) uint64.
    """
    if not 2 <= depth <= 20:
        raise ValueError(f"depth {depth} out of range (2..20) for a 64-bit key")
    v = np.asarray(voxels, dtype=np.uint64).reshape(-1, 3)
    key = np.zeros(v.shape[0], dtype=np.uint64)
    one = np.uint64(1)
    for level in range(depth - 1, 1, -1):
        for axis in range(3):
            key = (key << one) | ((v[:, 2 - axis] >> np.uint64(level)) & one)
    local = v & np.uint64(3)
    leaf_bit = local[:, 0] + np.uint64(4) * local[:, 1] + np.uint64(16) * local[:, 2]
    out: NDArray[np.uint64] = (key << np.uint64(_LEAF_BITS)) | leaf_bit
    return out
