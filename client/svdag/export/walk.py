"""Walks over a DAG's octree for the exporters: leaves and full subtrees, in chunks.

The octree a DAG reduces is walked depth first from the root, level by level over numpy
arrays of nodes (never a Python loop per node), with at most ``max_nodes`` nodes
expanded at a time, so memory stays bounded whatever the grid. What comes out are
:class:`Piece` s: groups of subtrees of one level, each with its voxel origin, its node
index and, when asked, its *base*, the depth-first index (:mod:`svdag.voxel_order`) of
its first set voxel, which is where its colours start in the colour stream.

May import: numpy and :mod:`svdag.nodes`, :mod:`svdag.voxel_order` only.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from svdag.nodes import DagNodes, popcount8, popcount64
from svdag.voxel_order import sibling_prefix, subtree_counts

__all__ = [
    "OCTANT",
    "Piece",
    "Walk",
    "full_flags",
    "leaf_masks",
    "leaf_prefix",
    "subtrees_at",
    "voxel_count",
    "walk",
]

FULL_LEAF = np.uint64(0xFFFF_FFFF_FFFF_FFFF)
OCTANT = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)
"""(8, 3): the offset ``(dx, dy, dz)`` of child ``c = dx | dy << 1 | dz << 2``."""
_BITS8 = np.arange(8, dtype=np.int64)


@dataclass(frozen=True)
class Piece:
    """Subtrees of one level met by :func:`walk`.

    Attributes:
        level: their level (``depth - 2``: 4x4x4 leaves); their side is
            ``2^(depth - level)`` voxels.
        full: every voxel of each subtree is set (a *tile*); else they are leaves.
        origin: (k, 3) int64, each subtree's minimum voxel.
        node: (k,) int64, each subtree's node index in its level.
        base: (k,) uint64, each subtree's first depth-first voxel index, or None when
            not asked for.
    """

    level: int
    full: bool
    origin: NDArray[np.int64]
    node: NDArray[np.int64]
    base: NDArray[np.uint64] | None


def full_flags(dag: DagNodes) -> list[NDArray[np.bool_]]:
    """Which nodes have every voxel of their subtree set.

    Returns:
        ``D - 1`` (n_L,) bool arrays, root first, leaves last.
    """
    below = dag.leaves == FULL_LEAF
    flags = [below]
    for lvl in reversed(dag.interior):
        first = lvl.first_child()
        child_full = below[lvl.children].astype(np.int64)
        sums = np.add.reduceat(child_full, first[:-1]) if child_full.size else np.zeros(lvl.nodes)
        counts = np.diff(first)
        full = np.zeros(lvl.nodes, dtype=bool)
        has = counts > 0  # only an empty root has none (reduceat would misread it)
        full[has] = (lvl.masks[has] == 0xFF) & (sums[has] == 8)
        below = full
        flags.append(full)
    flags.reverse()
    return flags


@dataclass
class _Frame:
    level: int
    node: NDArray[np.int64]
    pos: NDArray[np.int64]  # (k, 3) position in units of the level's side
    base: NDArray[np.uint64] | None


class _Walker:
    """The state of one walk; see :func:`walk`."""

    def __init__(
        self,
        dag: DagNodes,
        order: Sequence[int],
        tiles_from: int | None,
        with_base: bool,
        box: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
    ) -> None:
        self.dag = dag
        self.leaf_level = dag.depth - 2
        self.order = np.asarray(order, dtype=np.int64)
        if sorted(self.order.tolist()) != list(range(8)):
            raise ValueError(f"order must be a permutation of 0..7, not {list(order)}")
        self.full = full_flags(dag) if tiles_from is not None else None
        self.tiles_from = tiles_from if tiles_from is not None else 0
        self.box = box
        self.firsts = [lvl.first_child() for lvl in dag.interior]
        self.prefixes: list[NDArray[np.uint64]] | None = None
        if with_base:
            counts = subtree_counts(dag)
            self.prefixes = [
                sibling_prefix(lvl, counts[i + 1]) for i, lvl in enumerate(dag.interior)
            ]

    def root(self) -> _Frame:
        base = np.zeros(1, dtype=np.uint64) if self.prefixes is not None else None
        return _Frame(0, np.zeros(1, np.int64), np.zeros((1, 3), np.int64), base)

    def empty(self) -> bool:
        if self.dag.interior:
            return int(self.dag.interior[0].masks[0]) == 0
        return int(self.dag.leaves[0]) == 0

    def expand(self, frame: _Frame) -> _Frame:
        """The children of ``frame``'s nodes, each node's in the walk's child order."""
        lvl = self.dag.interior[frame.level]
        masks = lvl.masks[frame.node].astype(np.int64)
        present = ((masks[:, None] >> self.order[None, :]) & 1).astype(bool)
        owner, column = np.nonzero(present)
        child = self.order[column]
        rank = popcount8((masks[owner] & ((1 << child) - 1)).astype(np.uint8))
        slot = self.firsts[frame.level][frame.node[owner]] + rank
        pos = 2 * frame.pos[owner] + OCTANT[child]
        base = None
        if frame.base is not None and self.prefixes is not None:
            base = frame.base[owner] + self.prefixes[frame.level][slot]
        nodes = lvl.children[slot].astype(np.int64)
        return self.clip(_Frame(frame.level + 1, nodes, pos, base))

    def clip(self, frame: _Frame) -> _Frame:
        """``frame`` less the subtrees outside the walk's box."""
        if self.box is None:
            return frame
        shift = self.dag.depth - frame.level
        lo = frame.pos << shift
        keep = np.all((lo < self.box[1]) & (lo + (1 << shift) > self.box[0]), axis=1)
        return _take(frame, keep)

    def tiles(self, frame: _Frame) -> tuple[Piece | None, _Frame]:
        """The full subtrees of ``frame`` large enough to be tiles, and the rest."""
        side_log2 = self.dag.depth - frame.level
        if self.full is None or side_log2 < self.tiles_from:
            return None, frame
        is_full = self.full[frame.level][frame.node]
        if not is_full.any():
            return None, frame
        return self.piece(_take(frame, is_full), True), _take(frame, ~is_full)

    def leaf_pieces(self, frame: _Frame) -> list[Piece]:
        """A frame of leaves as pieces: the full ones (when tiles go down to 4^3), the rest."""
        tiles, rest = self.tiles(frame)
        pieces = [tiles] if tiles is not None and tiles.node.size else []
        if rest.node.size:
            pieces.append(self.piece(rest, False))
        return pieces

    def piece(self, frame: _Frame, full: bool) -> Piece:
        origin = frame.pos << (self.dag.depth - frame.level)
        return Piece(frame.level, full, origin, frame.node, frame.base)


def _box(
    depth: int, x_range: tuple[int, int] | None, box: tuple[Sequence[int], Sequence[int]] | None
) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
    """The walk's box from its ``x_range`` and ``box`` arguments (None: the whole grid)."""
    if x_range is None and box is None:
        return None
    lo = np.zeros(3, dtype=np.int64)
    hi = np.full(3, 1 << depth, dtype=np.int64)
    if box is not None:
        lo = np.maximum(lo, np.asarray(box[0], dtype=np.int64))
        hi = np.minimum(hi, np.asarray(box[1], dtype=np.int64))
    if x_range is not None:
        lo[0], hi[0] = max(lo[0], x_range[0]), min(hi[0], x_range[1])
    return lo, hi


def subtrees_at(dag: DagNodes, level: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The non-empty subtrees of one level (``0 <= level <= depth - 2``).

    Returns:
        pos: (k, 3) int64, each subtree's position in units of its side
            (``2^(depth - level)`` voxels), in depth-first order.
        node: (k,) int64, each one's node index in its level.
    """
    walker = _Walker(dag, range(8), None, False, None)
    frame = walker.root()
    if walker.empty():
        return frame.pos[:0], frame.node[:0]
    while frame.level < level:
        frame = walker.expand(frame)
    return frame.pos, frame.node


def _take(frame: _Frame, keep: NDArray[np.bool_]) -> _Frame:
    base = frame.base[keep] if frame.base is not None else None
    return _Frame(frame.level, frame.node[keep], frame.pos[keep], base)


def _head(frame: _Frame, n: int) -> tuple[_Frame, _Frame | None]:
    """The first ``n`` subtrees of ``frame``, and the rest (None when none is left)."""
    if frame.node.shape[0] <= n:
        return frame, None
    cut = np.arange(frame.node.shape[0]) < n
    return _take(frame, cut), _take(frame, ~cut)


class Walk:
    """Walks of one DAG that share its tables (full flags, first children, colour
    prefixes: each a pass over the DAG), e.g. one walk per box: ``Walk(dag,
    tiles_from=3).pieces(box=...)`` yields what ``walk(dag, tiles_from=3, box=...)`` does.
    Arguments as :func:`walk`'s."""

    def __init__(
        self,
        dag: DagNodes,
        *,
        order: Sequence[int] = range(8),
        tiles_from: int | None = None,
        with_base: bool = False,
    ) -> None:
        self._walker = _Walker(dag, order, tiles_from, with_base, None)

    @property
    def full(self) -> list[NDArray[np.bool_]] | None:
        """:func:`full_flags` of the DAG when the walk makes tiles, else None."""
        return self._walker.full

    def pieces(
        self,
        *,
        x_range: tuple[int, int] | None = None,
        box: tuple[Sequence[int], Sequence[int]] | None = None,
        max_nodes: int = 1 << 15,
    ) -> Iterator[Piece]:
        """The pieces of one walk (see :func:`walk`)."""
        walker = copy.copy(self._walker)
        walker.box = _box(walker.dag.depth, x_range, box)
        return _pieces(walker, max_nodes)


def walk(
    dag: DagNodes,
    *,
    order: Sequence[int] = range(8),
    tiles_from: int | None = None,
    with_base: bool = False,
    x_range: tuple[int, int] | None = None,
    box: tuple[Sequence[int], Sequence[int]] | None = None,
    max_nodes: int = 1 << 15,
) -> Iterator[Piece]:
    """The octree's non-empty leaves, and its full subtrees as tiles, in chunks.

    Args:
        dag: the DAG.
        order: the order in which each node's children are visited, a permutation of the
            child indices ``c = dx | dy << 1 | dz << 2`` (default ascending ``c``).
        tiles_from: when given, a full subtree of side ``2^s >= 2^tiles_from`` voxels is
            yielded as one tile (``Piece.full``) instead of being walked into.
        with_base: compute each subtree's :attr:`Piece.base`.
        x_range: ``(lo, hi)``: only subtrees meeting voxels ``lo <= x < hi``.
        box: ``(lo, hi)``, each three voxel coordinates: only subtrees meeting the box
            ``lo <= (x, y, z) < hi`` (with ``x_range``: both).
        max_nodes: at most this many nodes are expanded at once (pieces of leaves then
            hold at most ``8 max_nodes``); the children of one node always come out in
            one piece.

    Yields:
        :class:`Piece` s. The leaves come out in depth-first order (children in
        ``order``); tiles come out as they are met, before the leaves of their siblings.
    """
    chosen = Walk(dag, order=order, tiles_from=tiles_from, with_base=with_base)
    return chosen.pieces(x_range=x_range, box=box, max_nodes=max_nodes)


def _pieces(walker: _Walker, max_nodes: int) -> Iterator[Piece]:
    if walker.empty():
        return
    stack = [walker.clip(walker.root())]
    while stack:
        frame, rest = _head(stack.pop(), max(1, max_nodes))
        if rest is not None:
            stack.append(rest)
        tiles, frame = walker.tiles(frame)
        if tiles is not None and tiles.node.size:
            yield tiles
        if frame.node.size == 0:
            continue
        if frame.level == walker.leaf_level:  # only a depth-2 root gets here
            yield walker.piece(frame, False)
            continue
        children = walker.expand(frame)
        if children.level == walker.leaf_level:
            yield from walker.leaf_pieces(children)
        elif children.node.size:
            stack.append(children)


def leaf_masks(dag: DagNodes, piece: Piece) -> NDArray[np.uint64]:
    """(k,) uint64: the masks of a piece of leaves (bit ``x + 4 y + 16 z``)."""
    if piece.full:
        return np.full(piece.node.shape[0], FULL_LEAF, dtype=np.uint64)
    out: NDArray[np.uint64] = dag.leaves[piece.node]
    return out


def leaf_prefix(masks: NDArray[np.uint64]) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    """Each leaf's 64 bits and, per bit, the set bits below it.

    Returns:
        bits: (k, 64) bool, bit ``b`` of each mask.
        below: (k, 64) int64, ``popcount(mask & ((1 << b) - 1))``.
    """
    as_bytes = np.ascontiguousarray(masks, dtype="<u8").view(np.uint8).reshape(-1, 8)
    bits = np.unpackbits(as_bytes, axis=1, bitorder="little").astype(bool)
    below = np.cumsum(bits, axis=1, dtype=np.int64) - bits
    return bits, below


def voxel_count(masks: NDArray[np.uint64]) -> int:
    """Set voxels of leaf masks."""
    return int(popcount64(masks).sum())
