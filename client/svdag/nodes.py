"""A sparse voxel DAG as arrays: the levels' child masks, child indices and leaf masks.

:class:`DagNodes` is the in-memory form of a ``.svdag`` file's payload
(``docs/format.md``): per interior level the child masks and the child indices (into
the next level, in increasing child index), and the 4x4x4 leaf masks. Its counts of
the octree it reduces (nodes per level, voxels, the octree's size) come from one
vectorized pass down the levels; nothing loops over nodes in Python.

May import: numpy only.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DagNodes", "InteriorLevel", "popcount8", "popcount64"]

_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def popcount8(masks: NDArray[np.integer[Any]]) -> NDArray[np.uint8]:
    """Number of set bits of each 8-bit child mask, shape as ``masks``."""
    return _POPCOUNT8[np.asarray(masks, dtype=np.uint8)]


def popcount64(values: NDArray[np.uint64]) -> NDArray[np.int64]:
    """Number of set bits of each 64-bit leaf mask, shape as ``values``."""
    if hasattr(np, "bitwise_count"):  # numpy >= 2: the CPU's popcount
        counted: NDArray[np.int64] = np.bitwise_count(np.asarray(values, np.uint64)).astype(
            np.int64
        )
        return counted
    as_bytes = np.ascontiguousarray(values, dtype="<u8").view(np.uint8)
    counts: NDArray[np.int64] = (
        _POPCOUNT8[as_bytes].reshape(*np.shape(values), 8).sum(axis=-1, dtype=np.int64)
    )
    return counts


@dataclass
class InteriorLevel:
    """One level of interior nodes.

    Attributes:
        masks: (n,) uint8, child mask of each node; bit ``c = dx | dy << 1 | dz << 2``.
        children: (sum(popcount(masks)),) uint32, node-major: the index, in the next
            level, of each present child of node 0, then of node 1, ... each node's
            children in increasing child index.
    """

    masks: NDArray[np.uint8]
    children: NDArray[np.uint32]

    @property
    def nodes(self) -> int:
        return int(self.masks.shape[0])

    def first_child(self) -> NDArray[np.int64]:
        """(n + 1,) int64: node ``i``'s children are ``children[first[i]:first[i+1]]``."""
        first = np.zeros(self.nodes + 1, dtype=np.int64)
        np.cumsum(popcount8(self.masks), out=first[1:])
        return first


@dataclass
class DagNodes:
    """A DAG of a ``2^depth`` grid, as arrays.

    Attributes:
        depth: ``D``; the grid is ``2^D`` voxels on a side.
        interior: the ``D - 2`` interior levels, root first (empty for ``D = 2``).
        leaves: (m,) uint64, the 4x4x4 leaf masks; voxel ``(x, y, z)`` of a leaf is
            bit ``x + 4 y + 16 z``.
    """

    depth: int
    interior: list[InteriorLevel]
    leaves: NDArray[np.uint64]
    _totals: _PathTotals | None = field(default=None, init=False, repr=False, compare=False)

    def level_nodes(self) -> list[int]:
        """Node count per level, root first, leaves last."""
        return [lvl.nodes for lvl in self.interior] + [int(self.leaves.shape[0])]

    def level_words(self) -> list[int]:
        """Payload words per level, root first."""
        words = [lvl.nodes + int(lvl.children.shape[0]) for lvl in self.interior]
        return [*words, 2 * int(self.leaves.shape[0])]

    def _path_totals(self) -> _PathTotals:
        """The octree's counts, from one pass down the levels (computed once).

        A node's path count is how many octree nodes it stands for: the root's is 1 and
        a node's is the sum of its parents' over every pointer to it. Only two levels'
        counts (float64, exact below 2^53: any grid up to depth 17 is far below) are
        held at a time, and the pointers are read in slices.
        """
        if self._totals is not None:
            return self._totals
        nodes: list[int] = []
        words = 0.0
        paths = np.ones(1, dtype=np.float64)
        below = [lvl.nodes for lvl in self.interior[1:]] + [int(self.leaves.shape[0])]
        for lvl, n_next in zip(self.interior, below, strict=False):
            counts = popcount8(lvl.masks)
            nodes.append(round(float(paths.sum())))
            words += float(np.dot(paths, 1.0 + counts))
            paths = _spread(paths, counts, lvl.children, n_next)
        nodes.append(round(float(paths.sum())) if paths.size else 0)
        words += 2.0 * float(paths.sum())
        voxels = round(float(np.dot(paths, popcount64(self.leaves)))) if self.leaves.size else 0
        self._totals = _PathTotals(nodes=nodes, words=round(words), voxels=voxels)
        return self._totals

    def set_octree_counts(self, svo_level_nodes: list[int], voxels: int) -> None:
        """Give the counts of the octree this DAG reduces where they are known already (a
        builder counts them as it reduces): the pass down the levels is then skipped.

        Args:
            svo_level_nodes: octree nodes per level, root first, leaves last (``depth - 1``).
            voxels: set voxels.
        """
        if len(svo_level_nodes) != self.depth - 1:
            raise ValueError(f"{len(svo_level_nodes)} level counts for a depth-{self.depth} DAG")
        nodes = [int(n) for n in svo_level_nodes]
        # An interior node is one mask word and a word per child: its level's nodes plus
        # the next level's; a leaf is two words.
        words = sum(nodes[i] + nodes[i + 1] for i in range(len(nodes) - 1)) + 2 * nodes[-1]
        self._totals = _PathTotals(nodes=nodes, words=words, voxels=int(voxels))

    def voxel_count(self) -> int:
        """Number of set voxels: leaf popcounts weighted by the paths that reach them."""
        return self._path_totals().voxels

    def svo_level_nodes(self) -> list[int]:
        """Node count per level of the octree this DAG reduces (no sharing), root first.

        An empty grid counts its (empty) root, as the file stores it.
        """
        return list(self._path_totals().nodes)

    def svo_bytes(self) -> int:
        """Bytes of that octree in this layout without sharing (docs/format.md, size accounting)."""
        return 4 * self._path_totals().words


@dataclass(frozen=True)
class _PathTotals:
    nodes: list[int]  # octree nodes per level, root first
    words: int  # the octree's payload words without sharing
    voxels: int  # set voxels


_SPREAD_SLICE = 1 << 26  # pointers per slice of _spread (bounds its float64 copies)


def _spread(
    paths: NDArray[np.float64],
    counts: NDArray[np.uint8],
    children: NDArray[np.uint32],
    n_next: int,
) -> NDArray[np.float64]:
    """The next level's path counts: each node's count added to each of its children.

    Args:
        paths: (n,) the level's path counts.
        counts: (n,) its nodes' child counts.
        children: (sum(counts),) its child pointers, node-major.
        n_next: nodes of the next level.
    """
    first = np.zeros(paths.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=first[1:])
    # Node boundaries about _SPREAD_SLICE pointers apart.
    cuts = np.searchsorted(first, np.arange(0, int(first[-1]), _SPREAD_SLICE, dtype=np.int64))
    bounds = [*np.unique(cuts).tolist(), paths.shape[0]]
    out = np.zeros(n_next, dtype=np.float64)
    for a, b in itertools.pairwise(bounds):
        per_child = np.repeat(paths[a:b], counts[a:b])
        out += np.bincount(children[first[a] : first[b]], weights=per_child, minlength=n_next)
    return out
