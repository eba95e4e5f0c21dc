"""Reduction of a sparse voxel octree to the minimal sparse voxel DAG.

Bottom up, level by level (Kämpe et al. 2013, Algorithm 1): the nodes of a level
are grouped by their full key, identical ones merged into one, and the level above
is built on the merged indices. A key is a leaf's 64-bit mask or, for an interior
node, its eight child slots (``child index + 1``, 0 for no child; the child mask
is the set of non-zero slots). Keys are compared whole: a hash only finds where to look.

:class:`DagReducer` keeps one :class:`NodeTable` per level, so that subtrees
reduced one brick at a time share their identical nodes with every other brick.
:meth:`DagReducer.finalize` then numbers the nodes canonically, top down, by first
use (breadth first, children in child-index order), so that the bytes written
depend on the voxels alone, not on how the grid was cut into bricks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from svdag.format import DagNodes, InteriorLevel
from svdag.nodes import popcount64
from svdag_service.builder import morton

EMPTY = -1
_PRIME = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def row_hash(rows: NDArray[np.uint32]) -> NDArray[np.uint64]:
    """A 64-bit hash of each row of an (n, k) uint32 array: (n,) uint64."""
    h = np.full(rows.shape[0], np.uint64(0x243F6A8885A308D3), dtype=np.uint64)
    for col in range(rows.shape[1]):
        h ^= rows[:, col].astype(np.uint64)
        h *= _PRIME
    h ^= h >> np.uint64(31)
    h *= _MIX1
    h ^= h >> np.uint64(29)
    h *= _MIX2
    h ^= h >> np.uint64(32)
    return h


class KeyTable(Protocol):
    """What the reducer needs of a level's table (:class:`NodeTable` or the device's)."""

    width: int
    count: int

    @property
    def rows(self) -> NDArray[np.uint32]: ...

    @property
    def nbytes(self) -> int: ...

    def insert(self, keys: NDArray[np.uint32]) -> NDArray[np.integer[Any]]:
        """Ids (int32 or int64) of (m, width) keys, adding the new ones."""
        ...


class NodeTable:
    """The distinct node keys of one level, each with a dense id (insertion order).

    An open-addressing hash table (linear probing, load <= 1/2) whose batch
    :meth:`insert` is vectorized over the batch. Keys are compared in full.

    Args:
        width: uint32 words per key (2 for leaves, 8 for interior nodes).
    """

    def __init__(self, width: int, capacity: int = 1 << 12) -> None:
        self.width = width
        self.count = 0
        self._rows = np.zeros((capacity, width), dtype=np.uint32)
        self._slots = np.full(2 * capacity, EMPTY, dtype=np.int64)

    @property
    def rows(self) -> NDArray[np.uint32]:
        """(count, width) uint32: the key of each id."""
        return self._rows[: self.count]

    @property
    def nbytes(self) -> int:
        return int(self._rows.nbytes + self._slots.nbytes)

    def _grow(self, need: int) -> None:
        if need <= self._rows.shape[0]:
            return
        capacity = self._rows.shape[0]
        while capacity < need:
            capacity *= 2
        rows = np.zeros((capacity, self.width), dtype=np.uint32)
        rows[: self.count] = self._rows[: self.count]
        self._rows = rows
        self._slots = np.full(2 * capacity, EMPTY, dtype=np.int64)
        ids = np.arange(self.count, dtype=np.int64)
        self._place(ids, row_hash(rows[: self.count]))

    def _place(self, ids: NDArray[np.int64], h: NDArray[np.uint64]) -> None:
        """Put ids whose keys are known to be absent (and distinct) into free slots."""
        mask = self._slots.shape[0] - 1
        pos = (h & np.uint64(mask)).astype(np.int64)
        pending = np.arange(ids.shape[0])
        while pending.size:
            free = pending[self._slots[pos[pending]] == EMPTY]
            won = self._claim(free, pos)
            self._slots[pos[won]] = ids[won]
            placed = np.zeros(ids.shape[0], dtype=bool)
            placed[won] = True
            pending = pending[~placed[pending]]
            pos[pending] = (pos[pending] + 1) & mask

    def _claim(self, free: NDArray[np.int64], pos: NDArray[np.int64]) -> NDArray[np.int64]:
        """Of the batch members ``free`` whose slot ``pos[i]`` is empty, one per slot wins."""
        mark = -2 - free
        self._slots[pos[free]] = mark
        won: NDArray[np.int64] = free[self._slots[pos[free]] == mark]
        return won

    def insert(self, keys: NDArray[np.uint32]) -> NDArray[np.int64]:
        """Ids of (m, width) keys, adding the new ones: (m,) int64.

        Equal keys, in the batch or already in the table, get the same id.
        """
        m = keys.shape[0]
        if m == 0:
            return np.zeros(0, dtype=np.int64)
        keys = np.ascontiguousarray(keys, dtype=np.uint32)
        self._grow(self.count + m)
        mask = self._slots.shape[0] - 1
        pos = (row_hash(keys) & np.uint64(mask)).astype(np.int64)
        result = np.full(m, EMPTY, dtype=np.int64)
        pending = np.arange(m)
        while pending.size:
            sid = self._slots[pos[pending]]
            occupied = sid != EMPTY
            cand = pending[occupied]
            if cand.size:
                ids = sid[occupied]
                same = np.all(self._rows[ids] == keys[cand], axis=1)
                result[cand[same]] = ids[same]
                other = cand[~same]
                pos[other] = (pos[other] + 1) & mask
            free = pending[~occupied]
            if free.size:
                # Several members may claim one slot; the losers look at it again
                # next round and find the winner's key (theirs, or another to pass).
                won = self._claim(free, pos)
                new_ids = self.count + np.arange(won.shape[0], dtype=np.int64)
                self._rows[new_ids] = keys[won]
                self._slots[pos[won]] = new_ids
                result[won] = new_ids
                self.count += int(won.shape[0])
            pending = pending[result[pending] == EMPTY]
        return result


def leaves_from_voxels(ijk: NDArray[np.integer]) -> tuple[NDArray[np.uint64], NDArray[np.uint64]]:
    """The 4x4x4 leaves holding a set of voxels.

    Args:
        ijk: (n, 3) integer voxel coordinates (duplicates allowed).

    Returns:
        codes: (m,) uint64, sorted distinct Morton codes of the leaves (coordinates ``ijk >> 2``).
        masks: (m,) uint64, each leaf's mask; voxel ``(x, y, z)`` of a leaf is bit ``x + 4y + 16z``.
    """
    v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    if v.shape[0] == 0:
        return np.zeros(0, np.uint64), np.zeros(0, np.uint64)
    codes = morton.encode(v >> 2)
    local = v & 3
    bits = np.left_shift(
        np.uint64(1), (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
    )
    order = np.argsort(codes, kind="stable")
    codes, bits = codes[order], bits[order]
    starts = np.flatnonzero(np.concatenate([[True], codes[1:] != codes[:-1]]))
    return codes[starts], np.bitwise_or.reduceat(bits, starts)


class DagReducer:
    """Bottom-up reduction into per-level tables shared by every brick of one grid.

    Level ``L`` (0 = root) covers cubes of ``2^(depth - L)`` voxels; level
    ``depth - 2`` is the 4x4x4 leaves. Codes are Morton codes of a node's cube
    among the cubes of its level.

    Args:
        depth: ``D``, the grid is ``2^D`` voxels a side (``D >= 2``).
        table: makes a level's table from its key width (default :class:`NodeTable`).
    """

    def __init__(self, depth: int, table: Callable[[int], KeyTable] = NodeTable) -> None:
        if depth < 2:
            raise ValueError(f"depth must be at least 2, not {depth}")
        self.depth = depth
        self.leaf_level = depth - 2
        self.tables = [table(8) for _ in range(self.leaf_level)] + [table(2)]
        self.svo_nodes = [0] * (self.leaf_level + 1)
        self.voxels = 0

    @property
    def nbytes(self) -> int:
        """Bytes held by the tables."""
        return sum(t.nbytes for t in self.tables)

    def add_leaves(
        self, codes: NDArray[np.uint64], masks: NDArray[np.uint64], top_level: int
    ) -> tuple[NDArray[np.uint64], NDArray[np.integer[Any]]]:
        """Reduce leaves up to ``top_level``.

        Args:
            codes: (n,) uint64, strictly increasing leaf Morton codes.
            masks: (n,) uint64, non-zero leaf masks.
            top_level: the level to stop at (``0`` for the whole grid, the brick's
                level for one brick).

        Returns:
            The codes (sorted) and table ids of the nodes at ``top_level`` that hold them.
        """
        keys = np.ascontiguousarray(masks, dtype="<u8").view("<u4").reshape(-1, 2)
        ids = self.tables[self.leaf_level].insert(keys.astype(np.uint32, copy=False))
        self.svo_nodes[self.leaf_level] += int(codes.shape[0])
        self.voxels += int(popcount64(masks).sum())
        return self.ascend(self.leaf_level, codes, ids, top_level)

    def ascend(
        self,
        level: int,
        codes: NDArray[np.uint64],
        ids: NDArray[np.integer[Any]],
        top_level: int,
    ) -> tuple[NDArray[np.uint64], NDArray[np.integer[Any]]]:
        """Build the levels above nodes of ``level`` up to ``top_level``.

        Args:
            level: the level of the given nodes.
            codes: (n,) uint64, their strictly increasing Morton codes.
            ids: (n,) integer, their ids in ``self.tables[level]``.
            top_level: the level to stop at, ``<= level``.
        """
        while level > top_level and codes.shape[0]:
            parent = codes >> np.uint64(3)
            starts = np.empty(codes.shape[0], dtype=bool)
            starts[0] = True
            np.not_equal(parent[1:], parent[:-1], out=starts[1:])
            # Each node's slot in the flat (parents, 8) keys: parent rank * 8 + octant.
            slot = np.cumsum(starts, dtype=np.int64)
            slot -= 1
            slot <<= 3
            slot |= (codes & np.uint64(7)).view(np.int64)
            codes = parent[starts]
            del parent, starts
            keys = np.zeros((codes.shape[0], 8), dtype=np.uint32)
            values = ids.astype(np.uint32)
            values += np.uint32(1)
            keys.reshape(-1)[slot] = values
            del slot, values
            level -= 1
            ids = self.tables[level].insert(keys)
            self.svo_nodes[level] += int(codes.shape[0])
        return codes, ids

    def finalize(self, root_id: int | None) -> DagNodes:
        """Number the nodes canonically and return the DAG.

        The tables are handed over level by level and released as they are read
        (to bound the peak memory): the reducer is spent afterwards.

        Args:
            root_id: the root's id in ``self.tables[0]``; ``None`` for an empty grid.
        """
        tables: list[KeyTable | None] = list(self.tables)
        self.tables = []
        if root_id is None:
            return empty_dag(self.depth)

        def take(level: int) -> NDArray[np.uint32]:
            table = tables[level]
            assert table is not None
            tables[level] = None
            return table.rows

        counts = [t.count for t in tables if t is not None]
        order = np.array([root_id], dtype=np.int64)
        interior: list[InteriorLevel] = []
        bit = np.left_shift(np.uint8(1), np.arange(8, dtype=np.uint8))
        for level in range(self.leaf_level):
            masks, seq = _masks_and_children(take(level), order, bit)
            n_below = counts[level + 1]
            position = np.arange(seq.shape[0], dtype=np.uint32)
            first = np.full(n_below, seq.shape[0], dtype=np.uint32)
            np.minimum.at(first, seq, position)
            next_order = seq[first[seq] == position]
            del first
            rank = np.zeros(n_below, dtype=np.uint32)
            rank[next_order] = position[: next_order.shape[0]]
            del position
            interior.append(InteriorLevel(masks=masks, children=rank[seq]))
            order = next_order
        leaf_rows = np.ascontiguousarray(take(self.leaf_level)[order])
        leaves = leaf_rows.view("<u8").reshape(-1).astype(np.uint64)
        dag = DagNodes(depth=self.depth, interior=interior, leaves=leaves)
        dag.set_octree_counts(self.svo_nodes, self.voxels)
        return dag


def _masks_and_children(
    rows: NDArray[np.uint32], order: NDArray[np.integer], bit: NDArray[np.uint8]
) -> tuple[NDArray[np.uint8], NDArray[np.uint32]]:
    """Child masks and child ids of the nodes ``order`` of a level, in that order.

    Args:
        rows: (n, 8) the level's keys by table id (child id + 1 per slot, 0 = none).
        order: (n,) the table ids in storage order.
        bit: (8,) uint8, ``1 << c``.

    Returns:
        masks: (n,) uint8; children: the child ids, node by node, each in child order.
        Gathered in slices so the reordered rows never exist whole beside ``rows``.
    """
    step = 1 << 22
    masks = np.empty(order.shape[0], dtype=np.uint8)
    pieces: list[NDArray[np.uint32]] = []
    for start in range(0, order.shape[0], step):
        part = rows[order[start : start + step]]
        present = part != 0
        masks[start : start + step] = (present * bit).sum(axis=1, dtype=np.uint32)
        pieces.append(part[present] - np.uint32(1))
    return masks, np.concatenate(pieces) if pieces else np.zeros(0, np.uint32)


def empty_dag(depth: int) -> DagNodes:
    """The DAG of an empty grid: a root with mask 0 and nothing else."""
    if depth == 2:
        return DagNodes(depth=2, interior=[], leaves=np.zeros(1, dtype=np.uint64))
    interior = [InteriorLevel(masks=np.zeros(1, np.uint8), children=np.zeros(0, np.uint32))]
    interior += [
        InteriorLevel(masks=np.zeros(0, np.uint8), children=np.zeros(0, np.uint32))
        for _ in range(depth - 3)
    ]
    return DagNodes(depth=depth, interior=interior, leaves=np.zeros(0, dtype=np.uint64))


def reduce_leaves(depth: int, codes: NDArray[np.uint64], masks: NDArray[np.uint64]) -> DagNodes:
    """The minimal DAG of a whole grid given its leaves (codes sorted, masks non-zero)."""
    reducer = DagReducer(depth)
    if codes.shape[0] == 0:
        return reducer.finalize(None)
    _, root = reducer.add_leaves(codes, masks, 0)
    return reducer.finalize(int(root[0]))


def dag_from_voxels(ijk: NDArray[np.integer], depth: int) -> DagNodes:
    """The minimal DAG of a set of voxels.

    Args:
        ijk: (n, 3) integer voxel coordinates in ``0 .. 2^depth - 1`` (duplicates allowed).
        depth: ``D``, the grid is ``2^D`` voxels on a side.
    """
    v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    if v.size and (v.min() < 0 or v.max() >= 1 << depth):
        raise ValueError(f"voxel coordinates outside the 2^{depth} grid")
    codes, masks = leaves_from_voxels(v)
    return reduce_leaves(depth, codes, masks)
