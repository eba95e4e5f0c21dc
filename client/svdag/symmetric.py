"""DAGs whose pointers carry mirrors: the data model, canonical forms and expansion.

A *mirror* is ``m = mx | my << 1 | mz << 2`` (0..7): it flips the cube of a node along
each axis whose bit is set. Mirrors commute and are their own inverses, so composing two
is ``m1 ^ m2``. A *pointer* ``(id, t)`` stands for the stored node ``id`` seen through
mirror ``t``. Mirroring an interior node by ``m`` moves child ``c`` to ``c ^ m`` and
composes each child pointer's mirror with ``m``; mirroring a 4x4x4 leaf reverses its bit
order along the flipped axes (voxel ``(x, y, z)`` is bit ``x + 4y + 16z``).

**Invariance groups.** A node's group is the set of all mirrors that leave it unchanged
(all 8 considered, diagonal ones such as ``x ^ y`` included), written as an 8-bit set (bit
``g`` set when ``g`` belongs; bit 0 always does). When node ``S`` is invariant under
``g``, the pointers ``(S, t)`` and ``(S, t ^ g)`` stand for the same subtree, so a pointer's
mirror is *normalized* to the smallest of its coset ``t ^ G`` (:data:`COSET_MIN`).

**Canonical form.** The key of a node is its child mask and its 8 child slots, each
``(child id + 1) << 3 | normalized mirror`` (0 for no child), or a leaf's mask. Of the 8
mirrored versions of a node, the canonical one has the smallest mirrored child mask and,
among those (the mirrors of one coset of the mask's own symmetry group), the
lexicographically smallest slots; a leaf's is its smallest mirrored mask. Ties (a node
invariant under some mirrors) go to the smallest mirror. Two nodes are equal up to a
mirror exactly when their canonical keys are equal, which is what makes a DAG of canonical
nodes *minimal under the relation*: no two stored nodes of a level are mirrors of each
other.

:class:`SymmetricDag` is the in-memory form; :func:`canonical_interior` and
:func:`canonical_leaves` compute canonical forms (the reader's checks and the numpy
reduction use them; the builder's reduction computes the interior ones with an OpenCL
kernel tested equal to them), :func:`invariance_groups` the groups of a stored DAG,
:func:`is_minimal` its minimality and :func:`to_plain` the plain DAG it stands for.
Everything is vectorized over a level: loops run over mirrors, candidate mirrors and
slices, never over nodes.

May import: numpy and :mod:`svdag.nodes` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag.nodes import DagNodes, InteriorLevel

__all__ = [
    "COSET_MIN",
    "MASK_MIRROR",
    "MIRRORS",
    "Analysis",
    "Canonical",
    "SymmetricDag",
    "SymmetricLevel",
    "analyse",
    "canonical_interior",
    "canonical_leaves",
    "invariance_groups",
    "is_minimal",
    "mirror_leaves",
    "mirror_masks",
    "slots",
    "to_plain",
]

MIRRORS = 8
"""Number of mirrors; mirror ``m`` flips x when bit 0 is set, y for bit 1, z for bit 2."""

_LEAF_SWAPS: tuple[tuple[tuple[int, int], ...], ...] = (
    ((0x3333333333333333, 2), (0x5555555555555555, 1)),  # x: reverse each 4-bit row
    ((0x00FF00FF00FF00FF, 8), (0x0F0F0F0F0F0F0F0F, 4)),  # y: reverse the rows of a slice
    ((0x00000000FFFFFFFF, 32), (0x0000FFFF0000FFFF, 16)),  # z: reverse the 16-bit slices
)

SLICE = 1 << 20
"""Nodes per slice of the per-level key arrays (bounds their memory)."""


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


def _candidate_table() -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Per child mask, the mirrors that give its smallest mirrored mask, ascending.

    Returns:
        candidates: (256, 8) uint8, row ``mask``'s first ``count[mask]`` entries.
        count: (256,) uint8, 1, 2, 4 or 8: the size of the mask's own symmetry group
            (the candidates are one coset of it).
    """
    mirrored = MASK_MIRROR.T  # [mask, m]
    best = mirrored == mirrored.min(axis=1, keepdims=True)
    count = best.sum(axis=1).astype(np.uint8)
    order = np.argsort(~best, axis=1, kind="stable").astype(np.uint8)
    return order, count


_CANDIDATES, _CANDIDATE_COUNT = _candidate_table()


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
            :class:`svdag.nodes.InteriorLevel`: the id, in the next level, of each child.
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
            group of each stored node as a set of mirrors.
        root_transform: the mirror that maps the stored root to the grid's root.

    The order of the nodes inside a level is free (the builder's reduction leaves them in
    the order it met them, a file stores them by reference count).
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
class Canonical:
    """The canonical forms of some nodes.

    Attributes:
        keys: (n, 8) uint32 slots of each canonical node, ``(id + 1) << 3 | mirror``
            (0: no child); for leaves (n,) uint64 canonical masks.
        mirrors: (n,) uint8, the smallest mirror mapping the canonical node to the node.
        groups: (n,) uint8, each node's invariance group.
    """

    keys: NDArray[np.uint32] | NDArray[np.uint64]
    mirrors: NDArray[np.uint8]
    groups: NDArray[np.uint8]


def canonical_leaves(leaves: NDArray[np.uint64]) -> Canonical:
    """Canonical 4x4x4 leaves: the smallest mask over the 8 mirrors, groups, mirrors."""
    best = np.array(leaves, dtype=np.uint64, copy=True)
    best_m = np.zeros(best.shape[0], dtype=np.uint8)
    group = np.ones(best.shape[0], dtype=np.uint8)
    for m in range(1, MIRRORS):
        v = mirror_leaves(leaves, m)
        less = v < best
        best[less] = v[less]
        best_m[less] = m
        group |= (v == leaves).astype(np.uint8) << np.uint8(m)
    return Canonical(best, best_m, group)


def slots(
    masks: NDArray[np.uint8], ids: NDArray[np.integer], transforms: NDArray[np.uint8]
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


def _normal_table() -> NDArray[np.uint32]:
    """(2048 * 8,) uint32: entry ``(group << 6 | t << 3 | m)`` is ``COSET_MIN[group, t ^ m]``,
    0 for ``group`` 0 (no child: every group holds mirror 0)."""
    group, t, m = np.meshgrid(np.arange(256), np.arange(8), np.arange(8), indexing="ij")
    table = COSET_MIN[group, t ^ m]
    table[0] = 0
    flat: NDArray[np.uint32] = table.reshape(-1).astype(np.uint32)
    return flat


_NORMAL = _normal_table()
_XOR_COLS = np.arange(8, dtype=np.intp)[None, :] ^ np.arange(8, dtype=np.intp)[:, None]


@dataclass
class _Slots:
    """Dense child slots of a slice of nodes, flattened node-major: (n * 8,) each.

    Attributes:
        high: uint32, ``(id + 1) << 3`` of each slot's child, 0 for no child.
        low: uint16, ``child's group << 6 | mirror << 3`` (an index of ``_NORMAL`` once
            a mirror is or-ed in), 0 for no child.
    """

    high: NDArray[np.uint32]
    low: NDArray[np.uint16]

    @classmethod
    def of(
        cls,
        masks: NDArray[np.uint8],
        ids: NDArray[np.integer],
        transforms: NDArray[np.uint8],
        groups_below: NDArray[np.uint8],
    ) -> _Slots:
        present = ((masks[:, None] >> np.arange(8, dtype=np.uint8)) & 1).astype(bool).reshape(-1)
        high = np.zeros(present.shape[0], dtype=np.uint32)
        low = np.zeros(present.shape[0], dtype=np.uint16)
        ids32 = np.asarray(ids, dtype=np.uint32)
        high[present] = (ids32 + np.uint32(1)) << np.uint32(3)
        low[present] = (groups_below[ids32].astype(np.uint16) << np.uint16(6)) | (
            transforms.astype(np.uint16) << np.uint16(3)
        )
        return cls(high, low)

    def mirrored(self, rows: NDArray[np.intp], m: NDArray[np.uint8]) -> NDArray[np.uint32]:
        """(r, 8) uint32 keys of nodes ``rows`` mirrored by ``m`` (one mirror a row).

        Slot ``c`` of the mirrored node is the original's slot ``c ^ m`` with its mirror
        composed with ``m`` and normalized.
        """
        at = (rows[:, None] << 3) | _XOR_COLS[m]
        normal = _NORMAL[self.low[at] | m[:, None].astype(np.uint16)]
        key: NDArray[np.uint32] = self.high[at] | normal
        return key


def _lex_less(a: NDArray[np.uint32], b: NDArray[np.uint32]) -> NDArray[np.bool_]:
    """(n,) bool: row ``i`` of ``a`` is lexicographically smaller than row ``i`` of ``b``."""
    differ = a != b
    first = differ.argmax(axis=1)
    rows = np.arange(a.shape[0])
    less: NDArray[np.bool_] = differ[rows, first] & (a[rows, first] < b[rows, first])
    return less


def _canonical_class(
    s: _Slots, rows: NDArray[np.intp], candidates: NDArray[np.uint8]
) -> tuple[NDArray[np.uint32], NDArray[np.uint8], NDArray[np.uint8]]:
    """Canonical keys, mirrors and groups of nodes ``rows``, each with its (r, c) candidate
    mirrors (one coset of its mask's symmetry group, ascending)."""
    own = s.mirrored(rows, candidates[:, 0])
    best = own.copy()
    best_m = candidates[:, 0].copy()
    group = np.ones(rows.shape[0], dtype=np.uint8)
    for j in range(1, candidates.shape[1]):
        key = s.mirrored(rows, candidates[:, j])
        less = _lex_less(key, best)
        best[less] = key[less]
        best_m[less] = candidates[less, j]
        g = candidates[:, j] ^ candidates[:, 0]  # an element of the mask's group
        same = np.all(key == own, axis=1)
        group |= same.astype(np.uint8) << g
    return best, best_m, group


def canonical_interior(
    masks: NDArray[np.uint8],
    children: NDArray[np.integer],
    transforms: NDArray[np.uint8],
    groups_below: NDArray[np.uint8],
) -> Canonical:
    """Canonical forms of interior nodes (a slice of a level, or all of it).

    Only the mirrors that give a node its smallest mirrored mask are tried (1, 2, 4 or
    8 of them), nodes grouped by how many.

    Args:
        masks: (n,) uint8 child masks.
        children: node-major child ids in the level below (int), one per present child.
        transforms: the children's mirrors (uint8), as ``children``.
        groups_below: the invariance group of each node of the level below.
    """
    s = _Slots.of(masks, children, transforms, groups_below)
    n = masks.shape[0]
    keys = np.zeros((n, 8), dtype=np.uint32)
    mirrors = np.zeros(n, dtype=np.uint8)
    groups = np.zeros(n, dtype=np.uint8)
    count = _CANDIDATE_COUNT[masks]
    for c in (1, 2, 4, 8):
        rows = np.flatnonzero(count == c)
        if rows.size:
            cands = _CANDIDATES[masks[rows], :c]
            keys[rows], mirrors[rows], groups[rows] = _canonical_class(s, rows, cands)
    return Canonical(keys, mirrors, groups)


@dataclass
class Analysis:
    """What the canonical forms of a stored DAG's nodes say about it.

    Attributes:
        groups: the invariance group of every stored node, per level, root first.
        minimal: no two stored nodes of a level are equal up to a mirror (None when not
            checked).
    """

    groups: list[NDArray[np.uint8]]
    minimal: bool | None


def analyse(sym: SymmetricDag, *, check_minimal: bool = True) -> Analysis:
    """The invariance groups of a stored DAG's nodes and, optionally, its minimality.

    One pass from the leaves up, in slices of nodes. The pointers' mirrors need not be
    normalized: neither groups nor canonical keys depend on it. Minimality compares the
    canonical keys (with the mirrored mask) by a 64-bit hash first, in full where hashes
    meet.
    """
    leaves = canonical_leaves(sym.leaves)
    below = leaves.groups
    groups = [below]
    leaf_keys = np.asarray(leaves.keys, dtype=np.uint64)[:, None]
    minimal = not check_minimal or not _has_equal(leaf_keys)
    for lvl in reversed(sym.interior):
        level = np.zeros(lvl.nodes, dtype=np.uint8)
        keys = np.zeros((lvl.nodes if check_minimal else 0, 9), dtype=np.uint32)
        for a, b, kids in _slices(lvl):
            part = canonical_interior(
                lvl.masks[a:b], lvl.children[kids], lvl.transforms[kids], below
            )
            level[a:b] = part.groups
            if check_minimal:
                keys[a:b, :8] = part.keys
                keys[a:b, 8] = mirror_masks(lvl.masks[a:b], part.mirrors)
        minimal = minimal and not (check_minimal and _has_equal(keys))
        below = level
        groups.insert(0, level)
    return Analysis(groups, minimal if check_minimal else None)


def invariance_groups(sym: SymmetricDag) -> list[NDArray[np.uint8]]:
    """The invariance group of every stored node, per level, root first."""
    return analyse(sym, check_minimal=False).groups


def is_minimal(sym: SymmetricDag) -> bool:
    """True when no two stored nodes of one level are equal up to a mirror."""
    return bool(analyse(sym).minimal)


def _slices(lvl: InteriorLevel) -> list[tuple[int, int, slice]]:
    """``(a, b, pointers)``: the level's nodes ``a..b-1`` in slices of :data:`SLICE`,
    with the slice of ``children`` that holds their pointers."""
    first = lvl.first_child()
    out = []
    for a in range(0, lvl.nodes, SLICE):
        b = min(a + SLICE, lvl.nodes)
        out.append((a, b, slice(int(first[a]), int(first[b]))))
    return out


def _has_equal(rows: NDArray[np.unsignedinteger[Any]]) -> bool:
    """Whether two rows of an (n, w) array are equal: a 64-bit hash of each row sorted,
    then the rows whose hash is not unique compared in full."""
    h = np.zeros(rows.shape[0], dtype=np.uint64)
    with np.errstate(over="ignore"):
        for col in range(rows.shape[1]):
            h ^= rows[:, col].astype(np.uint64)
            h *= np.uint64(0x9E3779B97F4A7C15)
            h ^= h >> np.uint64(29)
    order = np.argsort(h)
    meet = np.flatnonzero(h[order][1:] == h[order][:-1])
    if meet.size == 0:
        return False
    suspects = rows[np.unique(order[np.concatenate([meet, meet + 1])])]
    return bool(np.unique(suspects, axis=0).shape[0] < suspects.shape[0])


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
    slot_id, slot_t = slots(lvl.masks, lvl.children.astype(np.int64), lvl.transforms)
    masks = mirror_masks(lvl.masks[inst_id], inst_t)
    pieces: list[NDArray[np.int64]] = []
    for start in range(0, inst_id.shape[0], SLICE):
        node = inst_id[start : start + SLICE, None]
        t = inst_t[start : start + SLICE, None]
        cols = np.arange(8, dtype=np.uint8)[None, :] ^ t
        ids = slot_id[node, cols]
        present = ids >= 0
        kid = ids[present]
        normal = COSET_MIN[groups_below[kid], (slot_t[node, cols] ^ t)[present]]
        pieces.append((kid << 3) | normal.astype(np.int64))
    keys = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
    return masks, keys


def _first_use_ranks(
    keys: NDArray[np.int64], space: int
) -> tuple[NDArray[np.uint32], NDArray[np.int64]]:
    """Each key's rank among the distinct keys by first appearance, (k,) uint32, and the
    distinct keys in that order.

    Keys lie in ``0 .. space - 1``; linear in ``k + space`` (no sort).
    """
    first = np.full(space, keys.shape[0], dtype=np.int64)
    np.minimum.at(first, keys, np.arange(keys.shape[0], dtype=np.int64))
    fresh = keys[first[keys] == np.arange(keys.shape[0])]  # distinct keys, in order
    rank = np.zeros(space, dtype=np.uint32)
    rank[fresh] = np.arange(fresh.shape[0], dtype=np.uint32)
    ranks: NDArray[np.uint32] = rank[keys]
    return ranks, fresh


def to_plain(sym: SymmetricDag) -> DagNodes:
    """The plain DAG of a symmetric DAG, in canonical order (first use from the root).

    Instances of stored nodes are told apart by ``(id, normalized mirror)``, so that the
    result is minimal when ``sym`` is; it then equals the builder's plain DAG of the same
    voxels array for array, whatever the order of ``sym``'s nodes.
    """
    inst_id = np.zeros(1, dtype=np.int64)
    inst_t = np.full(1, sym.root_transform, dtype=np.uint8)
    interior: list[InteriorLevel] = []
    below_nodes = [*sym.level_nodes()[1:]]
    for lvl, groups_below, n_below in zip(sym.interior, sym.groups[1:], below_nodes, strict=True):
        masks, keys = _expand_level(lvl, groups_below, inst_id, inst_t)
        children, fresh = _first_use_ranks(keys, 8 * n_below)
        interior.append(InteriorLevel(masks=masks, children=children))
        inst_id, inst_t = fresh >> 3, (fresh & 7).astype(np.uint8)
    leaves = np.zeros(inst_id.shape[0], dtype=np.uint64)
    for m in range(MIRRORS):
        sel = inst_t == m
        leaves[sel] = mirror_leaves(sym.leaves[inst_id[sel]], m)
    return DagNodes(depth=sym.depth, interior=interior, leaves=leaves)
