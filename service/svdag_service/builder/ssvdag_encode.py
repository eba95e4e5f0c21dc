"""The SSVDAG encoding of a symmetric DAG: its payload and its ``.svdag`` file (version 2).

The layout is ``docs/format_ssvdag.md``'s (the reader is :mod:`svdag.ssvdag`): each
level's nodes ordered by how often the level above points to them (ties by first use
from the root), interior nodes as a 16-bit header (child mask, long-pointer flags) and one
16-bit pointer (3 mirror bits, 13-bit node number) per child among the first 8192 nodes of
the level below, or a 32-bit one (3 mirror bits, 29-bit halfword offset, or leaf number)
to the others; leaves as 64-bit masks.

:func:`order_for_file` puts a :class:`~svdag.symmetric.SymmetricDag` in the file's order,
:func:`to_payload` lays it out, :func:`encode_ssvdag` writes the whole file and
:func:`symmetric_file` is the builder's hook: a plain DAG in, the file and its statistics
out. Everything is vectorized over a level, in slices of nodes.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag.nodes import DagNodes, popcount8
from svdag.ssvdag import ENCODING, MAX_LONG, NTH_BIT, SHORT_BITS, SHORT_NODES
from svdag.symmetric import SymmetricDag, SymmetricLevel
from svdag_service.builder.symmetry import reduce_symmetric

__all__ = [
    "encode_ssvdag",
    "order_for_file",
    "payload_bytes",
    "symmetric_file",
    "symmetric_stats",
    "to_payload",
]

_SLICE = 1 << 20  # nodes per slice of the layout (bounds its temporaries)
_VERSION = 2


# ----------------------------------------------------------------------------- order


def _first_use(children: NDArray[np.uint32], n: int) -> NDArray[np.int64]:
    """(n,) int64: the position of the first pointer to each node (children in order)."""
    first = np.full(n, children.shape[0], dtype=np.int64)
    for a in range(0, children.shape[0], 1 << 24):
        part = children[a : a + (1 << 24)]
        np.minimum.at(first, part, np.arange(a, a + part.shape[0], dtype=np.int64))
    return first


def _permute_level(lvl: SymmetricLevel, order: NDArray[np.int64]) -> SymmetricLevel:
    """The level's nodes in the order ``order`` (new node ``r`` is old node ``order[r]``)."""
    first = lvl.first_child()
    counts = np.diff(first)[order]
    starts = np.repeat(first[:-1][order], counts)
    offsets = np.arange(starts.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    take = starts + offsets
    return SymmetricLevel(lvl.masks[order], lvl.children[take], lvl.transforms[take])


def _rank(order: NDArray[np.int64]) -> NDArray[np.uint32]:
    """The inverse of a permutation: ``rank[order[r]] = r`` (uint32)."""
    rank = np.empty(order.shape[0], dtype=np.uint32)
    rank[order] = np.arange(order.shape[0], dtype=np.uint32)
    return rank


def order_for_file(sym: SymmetricDag) -> SymmetricDag:
    """``sym`` with each level's nodes in the file's order, top down.

    Level ``L + 1``'s nodes are sorted by the number of level ``L``'s pointers to them,
    most first, ties by the position of their first pointer (level ``L`` in its final
    order): so the order depends on the DAG alone, not on ``sym``'s numbering.
    """
    if not sym.interior:
        return sym
    levels: list[SymmetricLevel] = []
    groups = [sym.groups[0]]
    leaves = sym.leaves
    below = [lvl.nodes for lvl in sym.interior[1:]] + [int(sym.leaves.shape[0])]
    current = sym.interior[0]
    for i, n in enumerate(below):
        refs = np.bincount(current.children, minlength=n)
        order = np.lexsort((_first_use(current.children, n), -refs))
        rank = _rank(order)
        levels.append(SymmetricLevel(current.masks, rank[current.children], current.transforms))
        groups.append(sym.groups[i + 1][order])
        if i + 1 < len(sym.interior):
            current = _permute_level(sym.interior[i + 1], order)
        else:
            leaves = sym.leaves[order]
    return SymmetricDag(sym.depth, levels, leaves, groups, sym.root_transform)


# ----------------------------------------------------------------------------- layout


def _node_sizes(lvl: SymmetricLevel) -> NDArray[np.int64]:
    """(n,) int64 halfwords of each node: its header, one per child, one more per long one."""
    longs = (lvl.children >= SHORT_NODES).astype(np.int64)
    first = lvl.first_child()
    per_node = np.zeros(lvl.nodes, dtype=np.int64)
    has = np.diff(first) > 0
    if longs.size:
        per_node[has] = np.add.reduceat(longs, first[:-1][has])
    return 1 + popcount8(lvl.masks).astype(np.int64) + per_node


def _starts(sizes: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n + 1,) int64: each node's first halfword in its level, then the level's end."""
    starts = np.zeros(sizes.shape[0] + 1, dtype=np.int64)
    np.cumsum(sizes, out=starts[1:])
    return starts


def _encode_slice(
    lvl: SymmetricLevel,
    a: int,
    b: int,
    first: NDArray[np.int64],
    starts: NDArray[np.int64],
    target: NDArray[np.int64] | None,
    out: NDArray[np.uint16],
) -> None:
    """Write nodes ``a..b-1`` of an interior level into its halfwords ``out``.

    Args:
        first: the level's :meth:`first_child`.
        starts: its nodes' first halfwords (:func:`_starts`).
        target: the halfword offset of each node of the level below, or None when the
            level below is the leaf level (a long pointer then holds the leaf number).
    """
    p0, p1 = int(first[a]), int(first[b])
    kids = lvl.children[p0:p1].astype(np.int64)
    t = lvl.transforms[p0:p1].astype(np.int64)
    counts = np.diff(first[a : b + 1])
    owner = np.repeat(np.arange(a, b), counts)
    local = np.arange(p0, p1) - first[owner]
    long = kids >= SHORT_NODES
    # Halfwords before each pointer inside its node: the header, the pointers before it
    # and one more for each long one among them.
    running = np.zeros(kids.shape[0] + 1, dtype=np.int64)
    np.cumsum(long, out=running[1:])
    longs_before = running[:-1] - np.repeat(running[first[a:b] - p0], counts)
    pos = starts[owner] + 1 + local + longs_before
    c = NTH_BIT[lvl.masks[owner], local].astype(np.int64)
    flags = np.bincount(owner - a, weights=(long << c), minlength=b - a).astype(np.uint16)
    out[starts[a:b]] = lvl.masks[a:b].astype(np.uint16) | (flags << np.uint16(8))
    short = ~long
    out[pos[short]] = ((t[short] << SHORT_BITS) | kids[short]).astype(np.uint16)
    value = kids[long] if target is None else target[kids[long]]
    word = (t[long] << 29) | value
    out[pos[long]] = (word & 0xFFFF).astype(np.uint16)
    out[pos[long] + 1] = (word >> 16).astype(np.uint16)


def _encode_level(
    lvl: SymmetricLevel,
    starts: NDArray[np.int64],
    target: NDArray[np.int64] | None,
    out: NDArray[np.uint16],
) -> None:
    """Write an interior level into its halfwords ``out`` (the padding stays 0)."""
    first = lvl.first_child()
    for a in range(0, lvl.nodes, _SLICE):
        _encode_slice(lvl, a, min(a + _SLICE, lvl.nodes), first, starts, target, out)


def _level_words(sym: SymmetricDag) -> list[int]:
    """Payload words of each level, root first: interior levels padded to whole words."""
    words = []
    for lvl in sym.interior:
        halfwords = int(_node_sizes(lvl).sum())
        words.append((halfwords + 1) // 2)
    return [*words, 2 * int(sym.leaves.shape[0])]


def to_payload(sym: SymmetricDag) -> tuple[NDArray[np.uint32], list[svdag_format.LevelInfo]]:
    """Lay out a symmetric DAG, already in the file's order (:func:`order_for_file`).

    Level by level from the leaves up, each interior level in slices of nodes: besides
    the payload, two levels' node offsets and one slice's temporaries.

    Returns:
        words: (W,) little-endian uint32, the payload.
        levels: each level's ``nodes``, ``offset`` and ``words`` (in 32-bit words).

    Raises:
        OverflowError: a long pointer's target lies beyond halfword ``2^29 - 1`` of its
            level (or leaf ``2^29 - 1``), or the payload has more than ``2^32`` words.
    """
    sizes = _level_words(sym)
    offsets = [0, *np.cumsum(sizes).tolist()]
    if offsets[-1] > 1 << 32:
        raise OverflowError("payload exceeds 2^32 words")
    if sym.leaves.shape[0] > MAX_LONG + 1:
        raise OverflowError(f"{sym.leaves.shape[0]} leaves: more than ssvdag can address")
    words = np.zeros(offsets[-1], dtype="<u4")
    leaf_at = offsets[len(sym.interior)]
    words[leaf_at:] = sym.leaves.astype("<u8").view("<u4")
    target: NDArray[np.int64] | None = None
    for li in reversed(range(len(sym.interior))):
        lvl = sym.interior[li]
        starts = _starts(_node_sizes(lvl))
        if li > 0 and lvl.nodes > SHORT_NODES and int(starts[lvl.nodes - 1]) > MAX_LONG:
            raise OverflowError(
                f"level {li} is {int(starts[-1])} halfwords: ssvdag's long pointers reach 2^29"
            )
        halfwords = words[offsets[li] : offsets[li + 1]].view("<u2")
        _encode_level(lvl, starts, target, halfwords)
        target = starts[:-1]
    infos = [
        svdag_format.LevelInfo(nodes=n, offset=int(offsets[i]), words=sizes[i])
        for i, n in enumerate(sym.level_nodes())
    ]
    return words, infos


# ----------------------------------------------------------------------------- file


def encode_ssvdag(
    sym: SymmetricDag,
    *,
    voxels: int,
    origin: tuple[float, float, float],
    voxel_size: float,
    extra: Mapping[str, Any] | None = None,
) -> bytes:
    """The bytes of an SSVDAG ``.svdag`` file (version 2, ``"encoding": "ssvdag"``).

    Args:
        sym: the minimal symmetric DAG (any node order: it is put in the file's order).
        voxels: number of set voxels.
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of one voxel, in mesh units.
        extra: more header keys (``"stats"``, ``"builder"``, ...), JSON-able.

    Raises:
        ValueError: a grid float64 cannot resolve, or an ``extra`` key the file uses.
        OverflowError: the DAG is beyond the encoding's addresses (:func:`to_payload`).
    """
    grid = Grid(origin=origin, voxel_size=voxel_size, depth=sym.depth)
    return _file(order_for_file(sym), voxels=voxels, grid=grid, extra=extra)


def _file(
    ordered: SymmetricDag, *, voxels: int, grid: Grid, extra: Mapping[str, Any] | None
) -> bytes:
    """:func:`encode_ssvdag` of a DAG already in the file's order."""
    problem = svdag_format.grid_problem(grid.origin, grid.voxel_size, ordered.depth)
    if problem is not None:
        raise ValueError(problem)
    words, infos = to_payload(ordered)
    n_words = int(words.shape[0])
    payload = words.tobytes()
    del words
    header: dict[str, Any] = {
        "format": "svdag",
        "version": _VERSION,
        "depth": ordered.depth,
        "leaf": svdag_format.LEAF_KIND,
        "levels": [{"nodes": i.nodes, "offset": i.offset, "words": i.words} for i in infos],
        "payload_words": n_words,
        "payload_crc32": zlib.crc32(payload),
        "voxels": int(voxels),
        "grid": {
            "origin": [float(c) for c in grid.origin],
            "voxel_size": float(grid.voxel_size),
        },
        "sections": [],
        "encoding": ENCODING,
        ENCODING: {"root_mirror": int(ordered.root_transform)},
    }
    for key, value in (extra or {}).items():
        if key in header:
            raise ValueError(f"header key {key!r} is reserved")
        header[key] = value
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return b"".join((svdag_format.MAGIC, struct.pack("<Q", len(text)), text, payload))


def payload_bytes(ordered: SymmetricDag) -> int:
    """``4 W``: the SSVDAG payload's size of a DAG in the file's order (the order decides
    which pointers are long), without laying it out."""
    return 4 * sum(_level_words(ordered))


def symmetric_stats(
    counts: Mapping[str, Any], plain: DagNodes, ordered: SymmetricDag
) -> dict[str, Any]:
    """The statistics object of an SSVDAG file, from its plain DAG's (``dag_counts``);
    ``ordered`` is the symmetric DAG in the file's order (:func:`order_for_file`).

    ``levels[].dag_nodes``, ``dag_nodes``, ``dag_bytes``, ``reduction`` and
    ``bits_per_voxel`` become the SSVDAG's; ``levels[].svdag_nodes``, ``svdag_nodes`` and
    ``svdag_bytes`` keep the plain DAG's (v1 payload bytes); ``symmetry_ratio`` is
    ``dag_bytes / svdag_bytes``; ``encoding`` is ``"ssvdag"``.
    """
    stats = dict(counts)
    stored = ordered.level_nodes()
    levels = [
        {**lv, "dag_nodes": n, "svdag_nodes": lv["dag_nodes"]}
        for lv, n in zip(counts["levels"], stored, strict=True)
    ]
    dag_bytes = payload_bytes(ordered)
    svdag_bytes = 4 * sum(plain.level_words())
    voxels = int(counts["voxels"])
    stats.update(
        {
            "encoding": ENCODING,
            "levels": levels,
            "dag_nodes": sum(stored),
            "svdag_nodes": sum(plain.level_nodes()),
            "dag_bytes": dag_bytes,
            "svdag_bytes": svdag_bytes,
            "symmetry_ratio": dag_bytes / svdag_bytes,
            "reduction": counts["svo_nodes"] / sum(stored),
            "bits_per_voxel": 8.0 * dag_bytes / voxels if voxels else 0.0,
        }
    )
    return stats


def symmetric_file(
    dag: DagNodes, grid: Grid, extra: Mapping[str, Any]
) -> tuple[dict[str, Any], bytes]:
    """The builder's hook: the SSVDAG file of a plain DAG and its statistics.

    Args:
        dag: the plain minimal DAG (the builder's, in canonical order).
        grid: its grid.
        extra: the header keys a plain file would get, with ``"stats"`` the plain DAG's
            ``dag_counts``; the file gets them with ``"stats"`` replaced by
            :func:`symmetric_stats`.

    Returns:
        the statistics written into the header, and the file's bytes.
    """
    ordered = order_for_file(reduce_symmetric(dag))
    stats = symmetric_stats(extra["stats"], dag, ordered)
    data = _file(ordered, voxels=int(stats["voxels"]), grid=grid, extra={**extra, "stats": stats})
    return stats, data
