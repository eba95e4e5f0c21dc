"""The minimal DAG under mirror symmetry (after Villanueva, Marton and Gobbetti 2016).

A *mirror* is ``m = mx | my << 1 | mz << 2`` (0..7): it flips the cube of a node along
each axis whose bit is set. Mirrors commute and are their own inverses, so composing
two is ``m1 ^ m2``. A *pointer* ``(id, t)`` stands for the stored node ``id`` seen
through mirror ``t``. Mirroring an interior node by ``m`` moves child ``c`` to
``c ^ m`` and composes each child pointer's mirror with ``m``; mirroring a 4x4x4 leaf
reverses its bit order along the flipped axes (voxel ``(x, y, z)`` is bit ``x + 4y + 16z``).

**Canonical form.** Level by level from the leaves up, each node of the plain DAG is
written as a key: its 8 child slots, each ``(canonical child id + 1) << 3 | mirror`` (0 for
no child), or its leaf mask. Of the keys of its 8 mirrored versions the lexicographically
smallest is the canonical node, stored once; the node is that canonical node seen through
the smallest mirror that gives it. A node's *invariance group* is the set of all mirrors
that leave it unchanged (all 8 considered, diagonal ones such as ``x ^ y`` included). When
node ``S`` is invariant under ``g``, the pointers ``(S, t)`` and ``(S, t ^ g)`` stand for the
same subtree, so every pointer's mirror is normalized to the smallest of its coset
``t ^ G``: two subtrees equal up to a mirror then get exactly equal keys, and no two stored
nodes of a level are equal under any mirror (the DAG is minimal under the relation).

:func:`reduce_symmetric` computes it from a plain :class:`svdag.format.DagNodes`,
:func:`to_plain` expands it back (to the plain DAG in its canonical order, array for
array), and :func:`plain_sizes` / :func:`symmetric_sizes` estimate encoded sizes.
Everything is vectorized over a level (loops run over the 8 mirrors and over slices).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from svdag.format import DagNodes, InteriorLevel
from svdag_service.builder.reduce import NodeTable

ScalarT = TypeVar("ScalarT", bound=np.generic)

MIRRORS = 8
"""Number of mirrors; mirror ``m`` flips x when bit 0 is set, y for bit 1, z for bit 2."""

_LEAF_SWAPS: tuple[tuple[tuple[int, int], ...], ...] = (
    ((0x3333333333333333, 2), (0x5555555555555555, 1)),  # x: reverse each 4-bit row
    ((0x00FF00FF00FF00FF, 8), (0x0F0F0F0F0F0F0F0F, 4)),  # y: reverse the rows of a slice
    ((0x00000000FFFFFFFF, 32), (0x0000FFFF0000FFFF, 16)),  # z: reverse the 16-bit slices
)

_SLICE = 1 << 20  # nodes per slice of the per-level key arrays (bounds their memory)
_MAX_BELOW = (1 << 29) - 1  # a slot key (id + 1) << 3 | mirror must fit in 32 bits


def _mask_mirror_table() -> NDArray[np.uint8]:
    """(8, 256) uint8: ``[m, mask]`` is the child mask with bit ``c`` moved to ``c ^ m``."""
    masks = np.arange(256, dtype=np.int64)
    table = np.zeros((MIRRORS, 256), dtype=np.int64)
    for m in range(MIRRORS):
        for c in range(8):
            table[m] |= ((masks >> c) & 1) << (c ^ m)
    return table.astype(np.uint8)


def _coset_min_table() -> NDArray[np.uint8]:
    """(256, 8) uint8: ``[group, t]`` is the smallest ``t ^ g`` over the mirrors ``g`` of a
    group given as an 8-bit set (bit ``g`` set when ``g`` belongs; 0 always does)."""
    t = np.arange(MIRRORS, dtype=np.uint8)
    table = np.tile(t, (256, 1))
    groups = np.arange(256)
    for g in range(1, MIRRORS):
        has = ((groups >> g) & 1).astype(bool)
        table[has] = np.minimum(table[has], t ^ np.uint8(g))
    return table


MASK_MIRROR = _mask_mirror_table()
COSET_MIN = _coset_min_table()


def mirror_leaves(leaves: NDArray[np.uint64], m: int) -> NDArray[np.uint64]:
    """The 4x4x4 leaf masks mirrored by ``m``: (n,) uint64, shape as ``leaves``.

    Voxel ``(x, y, z)`` moves to ``(3 - x, y, z)`` when bit 0 of ``m`` is set (likewise y, z):
    per flipped axis, two swaps of bit groups (halves, then quarters of the axis's span).
    """
    v: NDArray[np.uint64] = np.array(leaves, dtype=np.uint64, copy=True)
    for axis, swaps in enumerate(_LEAF_SWAPS):
        if not (m >> axis) & 1:
            continue
        for mask_value, shift in swaps:
            mask, s = np.uint64(mask_value), np.uint64(shift)
            v = np.bitwise_or((v >> s) & mask, (v & mask) << s, dtype=np.uint64)
    return v


def mirror_masks(masks: NDArray[np.integer], m: NDArray[np.integer] | int) -> NDArray[np.uint8]:
    """Child masks mirrored by ``m`` (a mirror or an array of them, broadcast): uint8."""
    return MASK_MIRROR[np.asarray(m, dtype=np.intp), np.asarray(masks, dtype=np.intp)]


@dataclass
class SymmetricLevel(InteriorLevel):
    """One interior level of a symmetric DAG.

    Attributes:
        masks: (n,) uint8, child mask of each stored node (bit ``c = dx + 2dy + 4dz``).
        children: (k,) uint32, node-major and in increasing child index as in
            :class:`svdag.format.InteriorLevel`: the id, in the next level, of each child.
        transforms: (k,) uint8, the mirror (0..7) to apply to each child, normalized to the
            smallest of its coset under the child's invariance group.
    """

    transforms: NDArray[np.uint8]


@dataclass
class SymmetricDag:
    """A DAG whose pointers carry mirrors, minimal under mirror symmetry.

    Attributes:
        depth: ``D``; the grid is ``2^D`` voxels on a side.
        interior: the ``D - 2`` interior levels, root first (empty for ``D = 2``).
        leaves: (m,) uint64, the canonical 4x4x4 leaf masks.
        groups: ``D - 1`` arrays, root level first: (n,) uint8 per level, the invariance
            group of each stored node as a set of mirrors (bit ``g`` set when mirroring the
            node by ``g`` leaves it unchanged; bit 0 always set).
        root_transform: the mirror that maps the stored root to the grid's root.

    Nodes of each level are numbered by first use from the root (breadth first, children in
    child-index order), as the plain DAG's canonical order.
    """

    depth: int
    interior: list[SymmetricLevel]
    leaves: NDArray[np.uint64]
    groups: list[NDArray[np.uint8]]
    root_transform: int

    def level_nodes(self) -> list[int]:
        """Stored node count per level, root first, leaves last."""
        return [lvl.nodes for lvl in self.interior] + [int(self.leaves.shape[0])]


@dataclass
class _Reduced:
    """One level reduced: the stored nodes and where each plain node went."""

    level: SymmetricLevel | None  # None for the leaf level
    leaves: NDArray[np.uint64] | None  # the leaf level's stored masks
    groups: NDArray[np.uint8]  # (stored,) invariance groups
    ids: NDArray[np.int64]  # (plain,) the stored node of each plain node
    transforms: NDArray[np.uint8]  # (plain,) the mirror mapping that stored node to it


def _reduce_leaves(leaves: NDArray[np.uint64]) -> _Reduced:
    """Canonicalize the leaf level: smallest mask over the 8 mirrors, groups, mapping."""
    best = leaves.copy()
    best_m = np.zeros(leaves.shape[0], dtype=np.uint8)
    group = np.ones(leaves.shape[0], dtype=np.uint8)
    for m in range(1, MIRRORS):
        v = mirror_leaves(leaves, m)
        less = v < best
        best[less] = v[less]
        best_m[less] = m
        group |= (v == leaves).astype(np.uint8) << np.uint8(m)
    stored, ids = np.unique(best, return_inverse=True)
    groups = np.zeros(stored.shape[0], dtype=np.uint8)
    groups[ids] = group
    return _Reduced(None, stored, groups, ids.reshape(-1).astype(np.int64), best_m)


def _slots(
    masks: NDArray[np.uint8], ids: NDArray[np.int64], transforms: NDArray[np.uint8]
) -> tuple[NDArray[np.int64], NDArray[np.uint8]]:
    """Dense child slots of nodes: (n, 8) int64 child ids (-1: no child), (n, 8) uint8 mirrors.

    ``ids`` and ``transforms`` are the present children node-major, in child-index order.
    """
    present = ((masks[:, None] >> np.arange(8, dtype=np.uint8)) & 1).astype(bool)
    slot_id = np.full(present.shape, -1, dtype=np.int64)
    slot_t = np.zeros(present.shape, dtype=np.uint8)
    slot_id[present] = ids
    slot_t[present] = transforms
    return slot_id, slot_t


def _mirrored_keys(
    slot_id: NDArray[np.int64], slot_t: NDArray[np.uint8], groups: NDArray[np.uint8], m: int
) -> NDArray[np.uint32]:
    """(n, 8) uint32 keys of nodes mirrored by ``m``; ``groups`` of the level below.

    Slot ``c`` of the mirrored node is the original's slot ``c ^ m`` with its mirror composed
    with ``m`` and normalized: ``(id + 1) << 3 | mirror``, 0 for no child.
    """
    perm = np.arange(8) ^ m
    ids = slot_id[:, perm]
    present = ids >= 0
    safe = np.where(present, ids, groups.shape[0])  # empty slots read a sentinel group
    group = np.append(groups, np.uint8(1))[safe]
    normal = COSET_MIN[group, slot_t[:, perm] ^ np.uint8(m)].astype(np.int64)
    return np.where(present, ((safe + 1) << 3) | normal, 0).astype(np.uint32)


def _lex_less(a: NDArray[np.uint32], b: NDArray[np.uint32]) -> NDArray[np.bool_]:
    """(n,) bool: row ``i`` of ``a`` is lexicographically smaller than row ``i`` of ``b``."""
    differ = a != b
    first = differ.argmax(axis=1)
    rows = np.arange(a.shape[0])
    less: NDArray[np.bool_] = differ[rows, first] & (a[rows, first] < b[rows, first])
    return less


def _canonical(
    slot_id: NDArray[np.int64], slot_t: NDArray[np.uint8], groups: NDArray[np.uint8]
) -> tuple[NDArray[np.uint32], NDArray[np.uint8], NDArray[np.uint8]]:
    """Canonical keys (n, 8) uint32, the mirror (n,) uint8 mapping each to its node (the
    smallest that does), and the nodes' invariance groups (n,) uint8."""
    own = _mirrored_keys(slot_id, slot_t, groups, 0)
    best = own.copy()
    best_m = np.zeros(own.shape[0], dtype=np.uint8)
    group = np.ones(own.shape[0], dtype=np.uint8)
    for m in range(1, MIRRORS):
        key = _mirrored_keys(slot_id, slot_t, groups, m)
        less = _lex_less(key, best)
        best[less] = key[less]
        best_m[less] = m
        group |= np.all(key == own, axis=1).astype(np.uint8) << np.uint8(m)
    return best, best_m, group


def _reduce_interior(level: InteriorLevel, below: _Reduced) -> _Reduced:
    """Canonicalize one interior level of the plain DAG, given its reduced level below."""
    if below.groups.shape[0] > _MAX_BELOW:
        raise ValueError(f"a level of {below.groups.shape[0]} nodes is too many to key")
    first = level.first_child()
    table = NodeTable(8)
    n = level.nodes
    ids = np.zeros(n, dtype=np.int64)
    transforms = np.zeros(n, dtype=np.uint8)
    plain_groups = np.zeros(n, dtype=np.uint8)
    for start in range(0, n, _SLICE):
        stop = min(start + _SLICE, n)
        kids = level.children[first[start] : first[stop]]
        slot_id, slot_t = _slots(level.masks[start:stop], below.ids[kids], below.transforms[kids])
        keys, transforms[start:stop], plain_groups[start:stop] = _canonical(
            slot_id, slot_t, below.groups
        )
        del slot_id, slot_t
        ids[start:stop] = table.insert(keys)
    groups = np.zeros(table.count, dtype=np.uint8)
    groups[ids] = plain_groups
    rows = table.rows
    present = rows != 0
    masks = (present.astype(np.uint8) << np.arange(8, dtype=np.uint8)).sum(axis=1, dtype=np.uint8)
    keyed = rows[present]
    stored = SymmetricLevel(
        masks=masks,
        children=(keyed >> np.uint32(3)) - np.uint32(1),
        transforms=(keyed & np.uint32(7)).astype(np.uint8),
    )
    return _Reduced(stored, None, groups, ids, transforms)


def _first_use(children: NDArray[np.integer], n: int) -> NDArray[np.int64]:
    """(n,) int64: the new number of each node below, by first appearance in ``children``."""
    _, first = np.unique(children, return_index=True)
    order = np.asarray(children)[np.sort(first)]
    rank = np.zeros(n, dtype=np.int64)
    rank[order] = np.arange(order.shape[0])
    return rank


def _renumber(
    levels: list[SymmetricLevel], leaves: NDArray[np.uint64], groups: list[NDArray[np.uint8]]
) -> tuple[list[SymmetricLevel], NDArray[np.uint64], list[NDArray[np.uint8]]]:
    """Renumber every level below the root by first use from the root (canonical order)."""
    out_levels: list[SymmetricLevel] = []
    out_groups = [groups[0]]
    sizes = [lvl.nodes for lvl in levels[1:]] + [int(leaves.shape[0])]
    rank: NDArray[np.int64] | None = None
    for i, lvl in enumerate(levels):
        if rank is not None:
            lvl = _permute_level(lvl, rank)
        rank = _first_use(lvl.children, sizes[i])
        out_levels.append(
            SymmetricLevel(lvl.masks, rank[lvl.children].astype(np.uint32), lvl.transforms)
        )
        out_groups.append(_permuted(groups[i + 1], rank))
    out_leaves = _permuted(leaves, rank) if rank is not None else leaves
    return out_levels, out_leaves, out_groups


def _permuted(values: NDArray[ScalarT], rank: NDArray[np.int64]) -> NDArray[ScalarT]:
    """``values`` reordered so that entry ``i`` moves to position ``rank[i]``."""
    out = np.empty_like(values)
    out[rank] = values
    return out


def _permute_level(lvl: SymmetricLevel, rank: NDArray[np.int64]) -> SymmetricLevel:
    """The level's nodes reordered so that node ``i`` moves to position ``rank[i]``."""
    order = np.empty_like(rank)
    order[rank] = np.arange(rank.shape[0])
    first = lvl.first_child()
    new_counts = np.diff(first)[order]
    starts = np.repeat(first[:-1][order], new_counts)
    offsets = np.arange(starts.shape[0]) - np.repeat(np.cumsum(new_counts) - new_counts, new_counts)
    take = starts + offsets
    return SymmetricLevel(lvl.masks[order], lvl.children[take], lvl.transforms[take])


def reduce_symmetric(dag: DagNodes) -> SymmetricDag:
    """The minimal DAG under mirror symmetry of a plain DAG (any node order).

    Args:
        dag: a plain DAG; equal nodes of a level may repeat (the result is minimal anyway).

    Raises:
        ValueError: a level below the root has more than ``2^29 - 1`` nodes (slot keys are
            32-bit).
    """
    below = _reduce_leaves(np.asarray(dag.leaves, dtype=np.uint64))
    assert below.leaves is not None
    leaves, groups = below.leaves, [below.groups]
    levels: list[SymmetricLevel] = []
    for plain in reversed(dag.interior):
        below = _reduce_interior(plain, below)
        assert below.level is not None
        levels.insert(0, below.level)
        groups.insert(0, below.groups)
    root_transform = int(below.transforms[0])
    if levels:
        levels, leaves, groups = _renumber(levels, leaves, groups)
    return SymmetricDag(dag.depth, levels, leaves, groups, root_transform)


def _expand_level(
    lvl: SymmetricLevel,
    groups_below: NDArray[np.uint8],
    inst_id: NDArray[np.int64],
    inst_t: NDArray[np.uint8],
) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """The plain nodes of instances ``(inst_id, inst_t)`` of a level's stored nodes.

    Returns:
        masks: (n,) uint8, each instance's child mask.
        keys: the instances below, ``id << 3 | normalized mirror`` (int64), node-major in
            child-index order: one per present child.
    """
    slot_id, slot_t = _slots(lvl.masks, lvl.children.astype(np.int64), lvl.transforms)
    masks = mirror_masks(lvl.masks[inst_id], inst_t)
    pieces: list[NDArray[np.int64]] = []
    for start in range(0, inst_id.shape[0], _SLICE):
        node = inst_id[start : start + _SLICE, None]
        t = inst_t[start : start + _SLICE, None]
        cols = np.arange(8, dtype=np.uint8)[None, :] ^ t
        ids = slot_id[node, cols]
        present = ids >= 0
        kid = ids[present]
        normal = COSET_MIN[groups_below[kid], (slot_t[node, cols] ^ t)[present]]
        pieces.append((kid << 3) | normal.astype(np.int64))
    keys = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
    return masks, keys


def to_plain(sym: SymmetricDag) -> DagNodes:
    """The plain DAG of a symmetric DAG, in canonical order (first use from the root).

    For a symmetric DAG reduced from a minimal plain DAG in canonical order (as the
    builder and the reader produce), the result equals that DAG array for array.
    """
    inst_id = np.zeros(1, dtype=np.int64)
    inst_t = np.full(1, sym.root_transform, dtype=np.uint8)
    interior: list[InteriorLevel] = []
    for lvl, groups_below in zip(sym.interior, sym.groups[1:], strict=True):
        masks, keys = _expand_level(lvl, groups_below, inst_id, inst_t)
        below, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")
        rank = np.empty(order.shape[0], dtype=np.uint32)
        rank[order] = np.arange(order.shape[0], dtype=np.uint32)
        interior.append(InteriorLevel(masks=masks, children=rank[inverse.reshape(-1)]))
        below = below[order]
        inst_id, inst_t = below >> 3, (below & 7).astype(np.uint8)
    leaves = np.zeros(inst_id.shape[0], dtype=np.uint64)
    for m in range(MIRRORS):
        sel = inst_t == m
        leaves[sel] = mirror_leaves(sym.leaves[inst_id[sel]], m)
    return DagNodes(depth=sym.depth, interior=interior, leaves=leaves)


@dataclass(frozen=True)
class SizeEstimate:
    """Node counts and estimated encoded sizes of a DAG.

    Attributes:
        nodes: stored nodes per level, root first, leaves last.
        pointers: child pointers over all interior levels.
        wide_bytes: with a 32-bit mask word per interior node, a 32-bit word per pointer
            (for a symmetric DAG: a 29-bit index and the 3 mirror bits) and 64-bit leaves.
            For a plain DAG this is exactly the ``.svdag`` v1 payload, ``4 W``.
        compact_bytes: with a 16-bit header per interior node (8-bit child mask, 8 bits
            saying which pointers are long), 16-bit pointers to the nodes whose rank by
            reference count (most referenced first, per level) fits the pointer's index
            bits (16 for a plain DAG, 13 beside the 3 mirror bits), 32-bit pointers to the
            others, and 64-bit leaves.
    """

    nodes: list[int]
    pointers: int
    wide_bytes: int
    compact_bytes: int

    @property
    def total_nodes(self) -> int:
        return sum(self.nodes)


def _estimate(
    masks: list[NDArray[np.uint8]],
    children: list[NDArray[np.uint32]],
    nodes: list[int],
    short_index_bits: int,
) -> SizeEstimate:
    """Sizes of interior levels (their masks and child ids) above ``nodes[-1]`` leaves."""
    pointers = sum(int(c.shape[0]) for c in children)
    interior_nodes = sum(int(m.shape[0]) for m in masks)
    leaf_bytes = 8 * nodes[-1]
    compact = leaf_bytes + 2 * interior_nodes + 2 * pointers
    for kids, n_below in zip(children, nodes[1:], strict=True):
        refs = np.sort(np.bincount(kids, minlength=n_below))[::-1]
        compact += 2 * int(refs[1 << short_index_bits :].sum())  # the long pointers
    wide = leaf_bytes + 4 * (interior_nodes + pointers)
    return SizeEstimate(nodes, pointers, wide, compact)


def plain_sizes(dag: DagNodes) -> SizeEstimate:
    """Sizes of a plain DAG (16-bit pointers hold a 16-bit index)."""
    return _estimate(
        [lvl.masks for lvl in dag.interior],
        [lvl.children for lvl in dag.interior],
        dag.level_nodes(),
        16,
    )


def symmetric_sizes(sym: SymmetricDag) -> SizeEstimate:
    """Sizes of a symmetric DAG (16-bit pointers hold 3 mirror bits and a 13-bit index)."""
    return _estimate(
        [lvl.masks for lvl in sym.interior],
        [lvl.children for lvl in sym.interior],
        sym.level_nodes(),
        13,
    )
