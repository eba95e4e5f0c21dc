"""The minimal DAG under mirror symmetry of a plain DAG (after Villanueva, Marton and
Gobbetti 2016), and estimates of encoded sizes.

The data model (:class:`~svdag.symmetric.SymmetricDag`), the mirrors, the canonical forms
and the expansion back to the plain DAG (:func:`~svdag.symmetric.to_plain`) live in the
client's :mod:`svdag.symmetric` (a reader needs them); this module adds the reduction:
level by level from the leaves up, each plain node is replaced by its canonical form
(:func:`~svdag.symmetric.canonical_interior`, in slices of nodes), and equal canonical
keys are merged in a key table. It runs in numpy (the reference: canonical forms in
threads, :class:`~svdag_service.builder.reduce.NodeTable`) or, given the OpenCL device,
on it (the builder's: the canonical forms of ``canonical.cl``, the device's key
tables). Since a pointer's mirror is normalized by its child's full invariance group
(all 8 mirrors, diagonal ones included), two subtrees equal up to a mirror get exactly
equal keys: no two stored nodes of a level are equal under any mirror (the DAG is
minimal under the relation).

:func:`plain_sizes` / :func:`symmetric_sizes` estimate encoded sizes (the exact SSVDAG
payload is :mod:`svdag_service.builder.ssvdag_encode`'s).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from numpy.typing import NDArray

from svdag.nodes import DagNodes, InteriorLevel
from svdag.symmetric import (
    Canonical,
    SymmetricDag,
    SymmetricLevel,
    canonical_interior,
    canonical_leaves,
)
from svdag_service.builder.reduce import KeyTable, NodeTable

if TYPE_CHECKING:
    from svdag_opencl.device import Device

__all__ = ["SizeEstimate", "plain_sizes", "reduce_symmetric", "symmetric_sizes", "threaded"]

_MAX_BELOW = (1 << 29) - 1  # a slot key (id + 1) << 3 | mirror must fit in 32 bits
_SLICE = 1 << 18  # plain nodes per slice of a level (a thread's piece of work)
WORKERS = max(1, min(4, os.cpu_count() or 1))
"""Threads that compute canonical forms (numpy releases the GIL in their array work)."""

ItemT = TypeVar("ItemT")
ResultT = TypeVar("ResultT")


def threaded(
    work: Callable[[ItemT], ResultT], items: Iterable[ItemT], workers: int = WORKERS
) -> Iterator[ResultT]:
    """``work(item)`` of each item, in order, computed by ``workers`` threads with at most
    ``2 * workers`` results pending (so memory holds a few slices, not a level)."""
    if workers <= 1:
        yield from map(work, items)
        return
    with ThreadPoolExecutor(workers) as pool:
        pending: list[Future[ResultT]] = []
        for item in items:
            pending.append(pool.submit(work, item))
            if len(pending) >= 2 * workers:
                yield pending.pop(0).result()
        for future in pending:
            yield future.result()


@dataclass
class _Reduced:
    """One level reduced: the stored nodes and where each plain node went."""

    level: SymmetricLevel | None  # None for the leaf level
    leaves: NDArray[np.uint64] | None  # the leaf level's stored masks
    groups: NDArray[np.uint8]  # (stored,) invariance groups
    ids: NDArray[np.uint32]  # (plain,) the stored node of each plain node
    transforms: NDArray[np.uint8]  # (plain,) the mirror mapping that stored node to it


def _reduce_leaves(leaves: NDArray[np.uint64]) -> _Reduced:
    """Canonicalize the leaf level: smallest mask over the 8 mirrors, groups, mapping."""
    c = canonical_leaves(leaves)
    stored: NDArray[np.uint64]
    stored, ids = np.unique(np.asarray(c.keys, dtype=np.uint64), return_inverse=True)
    groups = np.zeros(stored.shape[0], dtype=np.uint8)
    groups[ids] = c.groups
    return _Reduced(None, stored, groups, ids.reshape(-1).astype(np.uint32), c.mirrors)


def _reduce_interior(level: InteriorLevel, below: _Reduced, device: Device | None) -> _Reduced:
    """Canonicalize one interior level of the plain DAG, given its reduced level below.

    Slices of nodes are canonicalized (in threads, or on the ``device``) and entered
    into the level's key table in order (so the ids do not depend on the threads).
    """
    if below.groups.shape[0] > _MAX_BELOW:
        raise ValueError(f"a level of {below.groups.shape[0]} nodes is too many to key")
    first = level.first_child()
    n = level.nodes
    table = _key_table(device)  # grows with the stored nodes (a table sized for n would not)
    forms = _forms(device, below.groups)
    ids = np.zeros(n, dtype=np.uint32)
    transforms = np.zeros(n, dtype=np.uint8)
    plain_groups = np.zeros(n, dtype=np.uint8)

    def canonical(start: int) -> Canonical:
        stop = min(start + _SLICE, n)
        kids = level.children[first[start] : first[stop]]
        return forms(level.masks[start:stop], below.ids[kids], below.transforms[kids])

    starts = range(0, n, _SLICE)
    workers = WORKERS if device is None else 1  # (the device's kernels take every core)
    for start, c in zip(starts, threaded(canonical, starts, workers), strict=True):
        stop = start + c.mirrors.shape[0]
        transforms[start:stop], plain_groups[start:stop] = c.mirrors, c.groups
        ids[start:stop] = table.insert(c.keys.astype(np.uint32, copy=False))
    # Stored nodes numbered by their first plain node (whatever order the table gave
    # them within a slice): so the numbering, and the canonical choices it steers one
    # level up, depend on the plain DAG's order alone.
    order, ids = _by_first_use(ids, table.count)
    rows = table.rows[order]
    del table, order
    groups = np.zeros(rows.shape[0], dtype=np.uint8)
    groups[ids] = plain_groups
    del plain_groups
    return _Reduced(_stored_level(rows), None, groups, ids, transforms)


def _key_table(device: Device | None) -> KeyTable:
    """An empty key table of 8-word keys: numpy's, or the device's."""
    if device is None:
        return NodeTable(8)
    from svdag_service.builder.nodetable import DeviceNodeTable

    return DeviceNodeTable(device, 8)


def _forms(
    device: Device | None, groups_below: NDArray[np.uint8]
) -> Callable[[NDArray[np.uint8], NDArray[np.uint32], NDArray[np.uint8]], Canonical]:
    """The canonical forms of a level's nodes whose children have ``groups_below``:
    :func:`~svdag.symmetric.canonical_interior`, or its OpenCL kernel on ``device``."""
    if device is None:
        return lambda masks, kids, mirrors: canonical_interior(masks, kids, mirrors, groups_below)
    from svdag_service.builder.canonical_device import LevelForms

    return LevelForms(device, groups_below)


def _by_first_use(
    ids: NDArray[np.uint32], count: int
) -> tuple[NDArray[np.int64], NDArray[np.uint32]]:
    """Renumber ids ``0..count-1`` by first appearance in ``ids``: the old id of each new
    one, and ``ids`` renumbered."""
    first = np.full(count, ids.shape[0], dtype=np.int64)
    np.minimum.at(first, ids, np.arange(ids.shape[0], dtype=np.int64))
    order = np.argsort(first)
    rank = np.empty(count, dtype=np.uint32)
    rank[order] = np.arange(count, dtype=np.uint32)
    renumbered: NDArray[np.uint32] = rank[ids]
    return order, renumbered


def _stored_level(rows: NDArray[np.uint32]) -> SymmetricLevel:
    """The stored nodes of a level from their canonical keys, (n, 8) slots."""
    present = rows != 0
    masks = np.packbits(present, axis=1, bitorder="little").reshape(-1)
    keyed = rows[present]
    return SymmetricLevel(
        masks=masks,
        children=(keyed >> np.uint32(3)) - np.uint32(1),
        transforms=(keyed & np.uint32(7)).astype(np.uint8),
    )


def reduce_symmetric(dag: DagNodes, device: Device | None = None) -> SymmetricDag:
    """The minimal DAG under mirror symmetry of a plain DAG (any node order).

    Memory: besides the result, one level's map from plain to stored nodes (6 bytes a
    plain node), its key table (48 bytes a slot, at most twice as many slots as stored
    nodes plus a slice) and a few slices' temporaries.

    Args:
        dag: a plain DAG; equal nodes of a level may repeat (the result is minimal anyway).
        device: the OpenCL device to compute on (canonical forms and key tables), or
            None for numpy; the result is the same (the tables' ids are renumbered by
            first use).

    Returns:
        the symmetric DAG, each level's nodes in the order the reduction first met them
        (a function of ``dag``'s node order; files store them in their own order).

    Raises:
        ValueError: a level below the root has more than ``2^29 - 1`` nodes (slot keys are
            32-bit).
    """
    below = _reduce_leaves(np.asarray(dag.leaves, dtype=np.uint64))
    assert below.leaves is not None
    leaves, groups = below.leaves, [below.groups]
    levels: list[SymmetricLevel] = []
    for plain in reversed(dag.interior):
        below = _reduce_interior(plain, below, device)
        assert below.level is not None
        levels.insert(0, below.level)
        groups.insert(0, below.groups)
    return SymmetricDag(dag.depth, levels, leaves, groups, int(below.transforms[0]))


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
