"""Queries on a DAG's payload words in place: descents that follow word pointers.

The payload (``docs/format.md``) is read through a :class:`Words` source: a numpy array
(a memory-mapped file, or bytes in memory) or a remote file's page cache. Every query
here is vectorized over its points or nodes and follows the pointers as stored (word
indices), so nothing is converted to per-node arrays first:

- :func:`locate`: the descent of ``contains`` and of the ray casts;
- :func:`leaf_chunks`: the set leaves (of the octree, with repeats), depth first, in
  chunks of bounded size, optionally only those meeting a box;
- :func:`count_in_box`: set voxels in a box, equal subtrees counted once per level;
- :func:`color_index`: the depth-first index of voxels (the colour index), with the
  subtree counts of a version 2 file and the node numbers of :class:`LevelStarts`.

Every pointer a descent reads is checked to lie in the next level (and every mask to
use bits 0-7), so a source whose structure was not scanned (a remote file) cannot send
a query outside the payload; the answers on such a source are those of the file as
stored.

May import: numpy, :mod:`svdag._checks`, :mod:`svdag.nodes`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from svdag._checks import need
from svdag.nodes import popcount8, popcount64

__all__ = [
    "ArrayWords",
    "Layout",
    "LevelStarts",
    "Words",
    "color_index",
    "count_in_box",
    "leaf_chunks",
    "leaf_masks",
    "locate",
]

# Leaf bit of local voxel (x, y, z) is x + 4 y + 16 z; SUBBLOCK[b] selects the eight
# bits of the 2x2x2 sub-block b = bx | by << 1 | bz << 2 of a 4x4x4 leaf.
SUBBLOCK = np.array(
    [
        sum(
            1 << ((2 * bx + x) + 4 * (2 * by + y) + 16 * (2 * bz + z))
            for x in (0, 1)
            for y in (0, 1)
            for z in (0, 1)
        )
        for b in range(8)
        for bx, by, bz in [(b & 1, (b >> 1) & 1, (b >> 2) & 1)]
    ],
    dtype=np.uint64,
)
OCTANT = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)
LEAF_LOCAL = np.array([[b & 3, (b >> 2) & 3, (b >> 4) & 3] for b in range(64)], dtype=np.int64)
_BIT8 = np.arange(8, dtype=np.int64)
Box = tuple[NDArray[np.int64], NDArray[np.int64]]
"""A voxel box: (3,) int64 ``lo`` (inclusive) and ``hi`` (exclusive)."""


class Words(Protocol):
    """Where a payload's words are read from (word indices count from 0 at the payload)."""

    @property
    def size(self) -> int:
        """``W``, the number of payload words."""
        ...

    def take(self, index: NDArray[np.int64]) -> NDArray[np.uint32]:
        """The words at ``index`` (any shape, each in ``0 .. W - 1``), same shape."""
        ...

    def read(self, start: int, stop: int) -> NDArray[np.uint32]:
        """Words ``start .. stop - 1``, ``0 <= start <= stop <= W``."""
        ...


class ArrayWords:
    """Words of a numpy array: a view of a mapped file or of bytes in memory."""

    def __init__(self, array: NDArray[np.uint32]) -> None:
        self.array = array

    @property
    def size(self) -> int:
        return int(self.array.shape[0])

    def take(self, index: NDArray[np.int64]) -> NDArray[np.uint32]:
        out: NDArray[np.uint32] = self.array[index]
        return out

    def read(self, start: int, stop: int) -> NDArray[np.uint32]:
        return self.array[start:stop]


@dataclass(frozen=True)
class Layout:
    """Where the levels lie: ``offsets[L] .. offsets[L] + sizes[L] - 1`` are level ``L``'s
    words, root first, leaves (level ``depth - 2``) last."""

    depth: int
    offsets: tuple[int, ...]
    sizes: tuple[int, ...]

    @property
    def interior(self) -> int:
        """Number of interior levels, ``depth - 2``."""
        return self.depth - 2


@dataclass
class LevelStarts:
    """The node starts of one level: which of its words begin a node, and node numbers.

    Attributes:
        offset: the level's first word.
        words: its number of words.
        nodes: its number of nodes.
        bits: ``ceil(words / 8)`` uint8, bit ``j % 8`` of byte ``j // 8`` (little bit
            order) set when word ``offset + j`` starts a node; None for the leaf level,
            whose nodes start at every other word.
    """

    offset: int
    words: int
    nodes: int
    bits: NDArray[np.uint8] | None
    _blocks: NDArray[np.uint64] | None = field(default=None, init=False, repr=False)
    _prefix: NDArray[np.int64] | None = field(default=None, init=False, repr=False)

    @property
    def nbytes(self) -> int:
        """Bytes held (the bitmap, and the rank table once built)."""
        held = 0 if self.bits is None else int(self.bits.nbytes)
        return held + (0 if self._prefix is None else int(self._prefix.nbytes))

    def starts_in(self, a: int, b: int) -> NDArray[np.int64]:
        """Level-relative word indices of the node starts among words ``a .. b - 1``
        (``a`` a multiple of 8), increasing."""
        if self.bits is None:
            first = a + (a & 1)
            return np.arange(first, b, 2, dtype=np.int64)
        raw = np.unpackbits(self.bits[a // 8 : (b + 7) // 8], bitorder="little", count=b - a)
        return np.flatnonzero(raw) + a

    def rank(self, q: NDArray[np.int64]) -> NDArray[np.int64]:
        """Node number of each node start ``q`` (absolute word indices of this level)."""
        rel = q - self.offset
        if self.bits is None:
            out: NDArray[np.int64] = rel >> 1
            return out
        blocks, prefix = self._rank_table()
        block = rel >> 6
        below = (np.uint64(1) << (rel & 63).astype(np.uint64)) - np.uint64(1)
        ranked: NDArray[np.int64] = prefix[block] + popcount64(blocks[block] & below)
        return ranked

    def _rank_table(self) -> tuple[NDArray[np.uint64], NDArray[np.int64]]:
        """The bitmap as 64-bit blocks and the starts before each block (built once)."""
        if self._blocks is None or self._prefix is None:
            assert self.bits is not None
            padded = np.zeros(-(-self.bits.shape[0] // 8) * 8, dtype=np.uint8)
            padded[: self.bits.shape[0]] = self.bits
            self._blocks = padded.view("<u8").astype(np.uint64, copy=False)
            counts = popcount64(self._blocks)
            self._prefix = np.concatenate([np.zeros(1, np.int64), np.cumsum(counts)[:-1]])
        return self._blocks, self._prefix


# ----------------------------------------------------------------------------- reads


def _masks(src: Words, p: NDArray[np.int64], level: int) -> NDArray[np.int64]:
    """The child masks of the interior nodes at words ``p`` (of ``level``), checked."""
    masks = src.take(p).astype(np.int64)
    need(not np.any(masks >> 8), f"level {level}: a child mask uses bits 8-31")
    return masks


def _pointers(src: Words, at: NDArray[np.int64], lay: Layout, level: int) -> NDArray[np.int64]:
    """The pointers at words ``at`` of ``level``, each checked to reach a node's first
    word inside ``level + 1`` (a leaf: both its words)."""
    p = src.take(at).astype(np.int64)
    lo, size = lay.offsets[level + 1], lay.sizes[level + 1]
    room = size - 1 if level + 1 == lay.depth - 2 else size
    need(
        bool(np.all((p >= lo) & (p < lo + room))),
        f"level {level}: a child pointer leaves level {level + 1}",
    )
    return p


def leaf_masks(src: Words, p: NDArray[np.int64]) -> NDArray[np.uint64]:
    """(n,) uint64: the 64-bit leaves at words ``p`` (low word first)."""
    lo = src.take(p).astype(np.uint64)
    hi = src.take(p + 1).astype(np.uint64)
    out: NDArray[np.uint64] = lo | (hi << np.uint64(32))
    return out


def _octants(v: NDArray[np.int64], shift: int) -> NDArray[np.int64]:
    b = (v >> shift) & 1
    out: NDArray[np.int64] = b[:, 0] | (b[:, 1] << 1) | (b[:, 2] << 2)
    return out


def _rank(masks: NDArray[np.int64], octant: NDArray[np.int64]) -> NDArray[np.int64]:
    """Present children before child ``octant``."""
    return popcount8(masks & ((1 << octant) - 1)).astype(np.int64)


# ----------------------------------------------------------------------------- points


def locate(src: Words, lay: Layout, v: NDArray[np.int64]) -> NDArray[np.int64]:
    """Descend from the root to each voxel.

    Args:
        src: the payload.
        lay: its levels.
        v: (m, 3) int64 voxel indices, each in ``0 .. 2^depth - 1``.

    Returns:
        (m,) int64: -1 where the voxel is set; else ``k`` such that the voxel lies in
        an empty, aligned cube of ``2^k`` voxels on a side (the largest the DAG shows).
    """
    out = np.full(v.shape[0], -1, dtype=np.int64)
    idx = np.arange(v.shape[0])
    p = np.zeros(v.shape[0], dtype=np.int64)
    for li in range(lay.interior):
        shift = lay.depth - 1 - li
        octant = _octants(v[idx], shift)
        mask = _masks(src, p, li)
        has = ((mask >> octant) & 1).astype(bool)
        out[idx[~has]] = shift
        idx, p, mask, octant = idx[has], p[has], mask[has], octant[has]
        p = _pointers(src, p + 1 + _rank(mask, octant), lay, li)
    leaf = leaf_masks(src, p)
    local = v[idx] & 3
    bit = (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
    is_set = ((leaf >> bit) & np.uint64(1)).astype(bool)
    sub = (local[:, 0] >> 1) | ((local[:, 1] >> 1) << 1) | ((local[:, 2] >> 1) << 2)
    sub_empty = (leaf & SUBBLOCK[sub]) == 0
    out[idx] = np.where(is_set, -1, np.where(sub_empty, 1, 0))
    return out


# ----------------------------------------------------------------------------- walks


def _children(
    src: Words, lay: Layout, li: int, p: NDArray[np.int64], pos: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """The children of the level-``li`` nodes at words ``p`` whose cubes are at ``pos``
    ((k, 3), in units of their side): (owner row, child word, child position), each
    node's children in increasing child index."""
    masks = _masks(src, p, li)
    present = ((masks[:, None] >> _BIT8) & 1).astype(bool)
    owner, octant = np.nonzero(present)
    counts = present.sum(axis=1)
    rank = np.arange(owner.shape[0]) - (np.cumsum(counts) - counts)[owner]
    child = _pointers(src, p[owner] + 1 + rank, lay, li)
    return owner, child, 2 * pos[owner] + OCTANT[octant]


def _meets(pos: NDArray[np.int64], side: int, box: Box | None) -> NDArray[np.bool_]:
    """Whether each cube (corner ``pos * side``, (k, 3)) meets the box."""
    if box is None:
        return np.ones(pos.shape[0], dtype=bool)
    lo = pos * side
    out: NDArray[np.bool_] = np.all((lo < box[1]) & (lo + side > box[0]), axis=1)
    return out


def leaf_chunks(
    src: Words, lay: Layout, max_nodes: int, box: Box | None = None
) -> Iterator[tuple[NDArray[np.int64], NDArray[np.uint64]]]:
    """The octree's set leaves (no sharing), depth first, at most ``max_nodes`` at a time.

    A stack of per-level frontiers of at most ``8 max_nodes`` nodes each bounds the
    memory: ``O(depth max_nodes)``.

    Args:
        src: the payload.
        lay: its levels.
        max_nodes: most leaves per chunk.
        box: only leaves whose 4x4x4 cube meets this box (all of the leaf is yielded).

    Yields:
        corner: (k, 3) int64, each leaf's minimum voxel (multiples of 4).
        mask: (k,) uint64, its 4x4x4 mask (bit ``x + 4 y + 16 z``).
    """
    leaf_level = lay.depth - 2
    root = np.zeros(1, dtype=np.int64)
    stack = [(0, root, np.zeros((1, 3), dtype=np.int64))]
    while stack:
        li, p, pos = stack.pop()
        if p.shape[0] > max_nodes:
            stack.append((li, p[max_nodes:], pos[max_nodes:]))
            p, pos = p[:max_nodes], pos[:max_nodes]
        if li == leaf_level:
            masks = leaf_masks(src, p)
            keep = masks != 0
            if np.any(keep):
                yield 4 * pos[keep], masks[keep]
            continue
        _owner, child, cpos = _children(src, lay, li, p, pos)
        keep = _meets(cpos, 1 << (lay.depth - 1 - li), box)
        stack.append((li + 1, child[keep], cpos[keep]))


def count_in_box(src: Words, lay: Layout, box: Box) -> int:
    """Set voxels inside ``box``.

    Nodes that the box's faces cut are followed one by one (in chunks); a node wholly
    inside counts its whole subtree, and the subtrees wholly inside are followed level
    by level with equal nodes merged (a node reached along ``n`` paths is read once with
    weight ``n``), so each level costs at most its distinct nodes.
    """
    total = 0
    whole: list[list[NDArray[np.int64]]] = [[] for _ in range(lay.depth - 1)]
    leaf_level = lay.depth - 2
    stack = [(0, np.zeros(1, dtype=np.int64), np.zeros((1, 3), dtype=np.int64))]
    while stack:
        li, p, pos = stack.pop()
        side = 1 << (lay.depth - li)
        inside = _within(pos, side, box)
        whole[li].append(p[inside])
        p, pos = p[~inside], pos[~inside]
        if p.size == 0:
            continue
        if li == leaf_level:
            total += _cut_leaves(leaf_masks(src, p), pos, box)
            continue
        step = 1 << 16
        for a in range(0, p.shape[0], step):
            _owner, child, cpos = _children(src, lay, li, p[a : a + step], pos[a : a + step])
            keep = _meets(cpos, side // 2, box)
            stack.append((li + 1, child[keep], cpos[keep]))
    return total + _count_whole(src, lay, whole)


def _within(pos: NDArray[np.int64], side: int, box: Box) -> NDArray[np.bool_]:
    lo = pos * side
    out: NDArray[np.bool_] = np.all((lo >= box[0]) & (lo + side <= box[1]), axis=1)
    return out


def _merged(
    p: NDArray[np.int64], weight: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Equal words merged, their weights added."""
    unique, where = np.unique(p, return_inverse=True)
    added = np.bincount(where, weights=weight, minlength=unique.shape[0]).astype(np.float64)
    return unique.astype(np.int64), added


def _count_whole(src: Words, lay: Layout, whole: list[list[NDArray[np.int64]]]) -> int:
    """Voxels of the whole subtrees (their roots' words per level), pushed down level by
    level with equal nodes merged (float64 weights: exact below 2^53 paths, far beyond
    any grid of depth <= 17)."""
    p = np.zeros(0, dtype=np.int64)
    weight = np.zeros(0)
    for li in range(lay.depth - 1):
        found = np.concatenate(whole[li]) if whole[li] else np.zeros(0, np.int64)
        p, weight = _merged(
            np.concatenate([p, found]), np.concatenate([weight, np.ones(found.shape[0])])
        )
        if li == lay.depth - 2 or p.size == 0:
            continue
        owner, child, _pos = _children(src, lay, li, p, np.zeros((p.shape[0], 3), np.int64))
        p, weight = child, weight[owner]
    if p.size == 0:
        return 0
    return round(float(np.dot(weight, popcount64(leaf_masks(src, p)))))


def _cut_leaves(masks: NDArray[np.uint64], pos: NDArray[np.int64], box: Box) -> int:
    """Set voxels of leaves (cube corners ``4 pos``) inside the box."""
    local = LEAF_LOCAL[None, :, :] + 4 * pos[:, None, :]
    inside = np.all((local >= box[0]) & (local < box[1]), axis=2)  # (k, 64)
    bits = ((masks[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)).astype(bool)
    return int(np.count_nonzero(bits & inside))


# ----------------------------------------------------------------------------- colours


def color_index(
    src: Words,
    lay: Layout,
    starts: Sequence[LevelStarts],
    counts: Sequence[NDArray[np.unsignedinteger[Any]]],
    v: NDArray[np.int64],
) -> NDArray[np.int64]:
    """Each voxel's depth-first index (its colour index), or -1 where it is not set.

    Args:
        src: the payload.
        lay: its levels.
        starts: every level's node starts (node numbers of pointers).
        counts: the subtree counts of the interior levels, root first, by node number.
        v: (m, 3) int64 voxel indices, each in the grid.

    Returns:
        (m,) int64.
    """
    out = np.full(v.shape[0], -1, dtype=np.int64)
    idx = np.arange(v.shape[0])
    p = np.zeros(v.shape[0], dtype=np.int64)
    base = np.zeros(v.shape[0], dtype=np.int64)
    for li in range(lay.interior):
        octant = _octants(v[idx], lay.depth - 1 - li)
        mask = _masks(src, p, li)
        has = ((mask >> octant) & 1).astype(bool)
        idx, p, mask, octant, base = idx[has], p[has], mask[has], octant[has], base[has]
        rank = _rank(mask, octant)
        base = base + _siblings_before(src, lay, starts, counts, li, p, rank)
        p = _pointers(src, p + 1 + rank, lay, li)
    leaf = leaf_masks(src, p)
    local = v[idx] & 3
    bit = (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
    is_set = ((leaf >> bit) & np.uint64(1)).astype(bool)
    before = popcount64(leaf & ((np.uint64(1) << bit) - np.uint64(1)))
    out[idx[is_set]] = (base + before)[is_set]
    return out


def _siblings_before(
    src: Words,
    lay: Layout,
    starts: Sequence[LevelStarts],
    counts: Sequence[NDArray[np.unsignedinteger[Any]]],
    li: int,
    p: NDArray[np.int64],
    rank: NDArray[np.int64],
) -> NDArray[np.int64]:
    """(k,) int64: the voxels of the first ``rank`` children of the nodes at words ``p``."""
    row, slot = np.nonzero(np.arange(7)[None, :] < rank[:, None])
    child = _pointers(src, p[row] + 1 + slot, lay, li)
    if li + 1 == lay.depth - 2:
        sizes = popcount64(leaf_masks(src, child))
    else:
        sizes = counts[li + 1][starts[li + 1].rank(child)].astype(np.int64)
    out = np.zeros(p.shape[0], dtype=np.int64)
    np.add.at(out, row, sizes)
    return out
