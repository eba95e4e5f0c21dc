"""The SSVDAG encoding of a symmetric DAG: its payload and its ``.svdag`` file (version 2).

The layout is docs/format.md's "The ssvdag encoding" (the reader is :mod:`svdag.ssvdag`): each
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
from svdag_opencl.device import get_context

from svdag import format as svdag_format
from svdag import sections
from svdag.grid import Grid
from svdag.nodes import DagNodes, popcount8
from svdag.ssvdag import ENCODING, MAX_LONG, SHORT_BITS, SHORT_NODES
from svdag.symmetric import SymmetricDag, SymmetricLevel
from svdag.voxel_order import subtree_counts
from svdag_service.builder.symmetry import reduce_symmetric, threaded

__all__ = [
    "encode_ssvdag",
    "order_for_file",
    "payload_bytes",
    "symmetric_file",
    "symmetric_stats",
    "to_payload",
]

_SLICE = 1 << 18  # nodes per slice of the layout (a thread's piece; bounds temporaries)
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
    """The level's nodes in the order ``order`` (new node ``r`` is old node ``order[r]``),
    moved a slice of nodes at a time, in threads (the int64 temporaries are a few
    slices', not a level's)."""
    first = lvl.first_child()
    counts = np.diff(first)[order]
    new_first = np.zeros(order.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=new_first[1:])
    children = np.empty_like(lvl.children)
    transforms = np.empty_like(lvl.transforms)

    def move(a: int) -> None:  # (each slice writes its own pointers)
        b = min(a + _SLICE, order.shape[0])
        p0, p1 = int(new_first[a]), int(new_first[b])
        take = np.repeat(first[order[a:b]] - (new_first[a:b] - p0), counts[a:b])
        take += np.arange(p1 - p0)
        children[p0:p1] = lvl.children[take]
        transforms[p0:p1] = lvl.transforms[take]

    for _ in threaded(move, range(0, order.shape[0], _SLICE)):
        pass
    return SymmetricLevel(lvl.masks[order], children, transforms)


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
        # One sort key: fewer references first once negated, then the first use.
        refs = np.bincount(current.children, minlength=n).astype(np.int64)
        key = ((int(refs.max(initial=0)) - refs) << 32) | _first_use(current.children, n)
        order = np.argsort(key)
        rank = _rank(order)
        levels.append(SymmetricLevel(current.masks, rank[current.children], current.transforms))
        groups.append(sym.groups[i + 1][order])
        if i + 1 < len(sym.interior):
            current = _permute_level(sym.interior[i + 1], order)
        else:
            leaves = sym.leaves[order]
    return SymmetricDag(sym.depth, levels, leaves, groups, sym.root_transform)


# ----------------------------------------------------------------------------- layout


def _node_sizes(lvl: SymmetricLevel) -> NDArray[np.uint8]:
    """(n,) uint8 halfwords of each node: its header, one per child, one more per long one
    (at most 17)."""
    first = lvl.first_child()
    has = np.diff(first) > 0
    sizes = 1 + popcount8(lvl.masks)
    if lvl.children.size:
        longs = (lvl.children >= SHORT_NODES).astype(np.uint8)
        sizes[has] += np.add.reduceat(longs, first[:-1][has], dtype=np.uint8)
    return sizes


def _starts(sizes: NDArray[np.uint8]) -> NDArray[np.int64]:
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
    kids = lvl.children[p0:p1]
    t = lvl.transforms[p0:p1].astype(np.uint32)
    masks = lvl.masks[a:b]
    counts = popcount8(masks)
    long = kids >= SHORT_NODES
    # A pointer's halfword: its node's start, the header, the pointers before it and one
    # more for each long one among them (``running`` counts the slice's long pointers).
    running = np.zeros(kids.shape[0] + 1, dtype=np.int64)
    np.cumsum(long, out=running[1:])
    node_first = first[a:b] - p0
    base = starts[a:b] + 1 - node_first - running[node_first]
    pos = np.repeat(base, counts) + np.arange(p1 - p0) + running[:-1]
    present = ((masks[:, None] >> np.arange(8, dtype=np.uint8)) & 1).astype(bool)
    long_slots = np.zeros(present.shape, dtype=bool)
    long_slots[present] = long
    flags = np.packbits(long_slots, axis=1, bitorder="little").reshape(-1)
    out[starts[a:b]] = masks.astype(np.uint16) | (flags.astype(np.uint16) << np.uint16(8))
    value = kids if target is None else np.where(long, target[kids * long], kids)
    word = (t << np.uint32(29)) | value.astype(np.uint32)
    short16 = (t << np.uint32(SHORT_BITS)) | kids
    out[pos] = np.where(long, word, short16).astype(np.uint16)  # the low halves
    out[pos[long] + 1] = (word[long] >> np.uint32(16)).astype(np.uint16)


def _encode_level(
    lvl: SymmetricLevel,
    starts: NDArray[np.int64],
    target: NDArray[np.int64] | None,
    out: NDArray[np.uint16],
) -> None:
    """Write an interior level into its halfwords ``out`` (the padding stays 0), slices of
    nodes in threads (each writes its own halfwords)."""
    first = lvl.first_child()

    def encode(a: int) -> None:
        _encode_slice(lvl, a, min(a + _SLICE, lvl.nodes), first, starts, target, out)

    for _ in threaded(encode, range(0, lvl.nodes, _SLICE)):
        pass


def _level_words(sizes: list[NDArray[np.uint8]], leaves: int) -> list[int]:
    """Payload words of each level, root first: interior levels padded to whole words."""
    words = [(int(s.sum(dtype=np.int64)) + 1) // 2 for s in sizes]
    return [*words, 2 * leaves]


def payload_bytes(ordered: SymmetricDag) -> int:
    """``4 W``: the SSVDAG payload's size of a DAG in the file's order (the order decides
    which pointers are long), without laying it out."""
    sizes = [_node_sizes(lvl) for lvl in ordered.interior]
    return 4 * sum(_level_words(sizes, int(ordered.leaves.shape[0])))


def to_payload(sym: SymmetricDag) -> tuple[NDArray[np.uint32], list[svdag_format.LevelInfo]]:
    """Lay out a symmetric DAG, already in the file's order (:func:`order_for_file`).

    Level by level from the leaves up, each interior level in slices of nodes: besides
    the payload, a byte a node, two levels' node offsets and one slice's temporaries.

    Returns:
        words: (W,) little-endian uint32, the payload.
        levels: each level's ``nodes``, ``offset`` and ``words`` (in 32-bit words).

    Raises:
        OverflowError: a long pointer's target lies beyond halfword ``2^29 - 1`` of its
            level (or leaf ``2^29 - 1``), or the payload has more than ``2^32`` words.
    """
    node_sizes = [_node_sizes(lvl) for lvl in sym.interior]
    sizes = _level_words(node_sizes, int(sym.leaves.shape[0]))
    offsets = [0, *np.cumsum(sizes).tolist()]
    _check_addresses(sym, node_sizes, 4 * offsets[-1])
    words = np.zeros(offsets[-1], dtype="<u4")
    leaf_at = offsets[len(sym.interior)]
    words[leaf_at:] = sym.leaves.astype("<u8").view("<u4")
    target: NDArray[np.int64] | None = None
    for li in reversed(range(len(sym.interior))):
        lvl = sym.interior[li]
        starts = _starts(node_sizes[li])
        halfwords = words[offsets[li] : offsets[li + 1]].view("<u2")
        _encode_level(lvl, starts, target, halfwords)
        target = starts[:-1]
    infos = [
        svdag_format.LevelInfo(nodes=n, offset=int(offsets[i]), words=sizes[i])
        for i, n in enumerate(sym.level_nodes())
    ]
    return words, infos


def _check_addresses(sym: SymmetricDag, node_sizes: list[NDArray[np.uint8]], size: int) -> None:
    """Refuse, before anything is laid out, a DAG whose payload (``size`` bytes) the
    encoding cannot address (docs/format.md, "Limits (ssvdag)").

    Raises:
        OverflowError: naming the level and the limit.
    """
    why = "the ssvdag encoding cannot store this DAG"
    fix = f"(its payload would be {size:,} bytes); use the svdag encoding or a smaller depth"
    if size > 4 << 32:
        raise OverflowError(f"{why}: its payload passes 2^32 words {fix}")
    if sym.leaves.shape[0] > MAX_LONG + 1:
        leaves = sym.leaves.shape[0]
        raise OverflowError(f"{why}: {leaves:,} leaves pass the 2^29 a long pointer names {fix}")
    for li, lvl_sizes in enumerate(node_sizes):
        last = int(lvl_sizes[:-1].sum(dtype=np.int64))  # (the last node's first halfword)
        if li > 0 and lvl_sizes.shape[0] > SHORT_NODES and last > MAX_LONG:
            raise OverflowError(
                f"{why}: level {li} is {int(lvl_sizes.sum(dtype=np.int64)):,} halfwords, past "
                f"the 2^29 a long pointer reaches {fix}"
            )


# ----------------------------------------------------------------------------- file


def encode_ssvdag(
    sym: SymmetricDag,
    *,
    voxels: int,
    origin: tuple[float, float, float],
    voxel_size: float,
    extra: Mapping[str, Any] | None = None,
    colors: bytes | None = None,
) -> bytes:
    """The bytes of an SSVDAG ``.svdag`` file (version 2, ``"encoding": "ssvdag"``).

    Args:
        sym: the minimal symmetric DAG (any node order: it is put in the file's order).
        voxels: number of set voxels.
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of one voxel, in mesh units.
        extra: more header keys (``"stats"``, ``"builder"``, ...), JSON-able.
        colors: the SVCC colour stream of the voxels in the grid's depth-first order
            (as for a plain file: :func:`svdag.colors.encode`), or None.

    Raises:
        ValueError: a grid float64 cannot resolve, an ``extra`` key the file uses, or
            ``colors`` is not an SVCC stream of ``voxels`` colours.
        OverflowError: the DAG is beyond the encoding's addresses (:func:`to_payload`).
    """
    problem = svdag_format.grid_problem(origin, voxel_size, sym.depth)
    if problem is not None:
        raise ValueError(problem)
    ordered = order_for_file(sym)
    words, infos = to_payload(ordered)
    grid = Grid(origin=origin, voxel_size=voxel_size, depth=sym.depth)
    return _file(ordered, words, infos, voxels=voxels, grid=grid, extra=extra, colors=colors)


def _file(
    ordered: SymmetricDag,
    words: NDArray[np.uint32],
    infos: list[svdag_format.LevelInfo],
    *,
    voxels: int,
    grid: Grid,
    extra: Mapping[str, Any] | None,
    colors: bytes | None = None,
) -> bytes:
    """The file of a DAG in the file's order and its payload (:func:`to_payload`); with
    ``colors``, the sections of a plain version 2 file with colours: the stored nodes'
    subtree counts (a mirror moves voxels, not their number) and the colour stream."""
    n_words = int(words.shape[0])
    # One copy of the payload: crc and join read the words' buffer in place.
    payload = np.ascontiguousarray(words, dtype="<u4").view(np.uint8).data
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
    tail = b""
    if colors is not None:
        counts = subtree_counts(DagNodes(ordered.depth, list(ordered.interior), ordered.leaves))
        keys, tail = sections.write(counts, colors, int(voxels), 4 * n_words)
        header.update(keys)
    for key, value in (extra or {}).items():
        if key in header or key in sections.KEYS:
            raise ValueError(f"header key {key!r} is reserved")
        header[key] = value
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return b"".join((svdag_format.MAGIC, struct.pack("<Q", len(text)), text, payload, tail))


def symmetric_stats(
    counts: Mapping[str, Any], plain: DagNodes, sym: SymmetricDag, dag_bytes: int
) -> dict[str, Any]:
    """The statistics object of an SSVDAG file, from its plain DAG's (``dag_counts``),
    its symmetric DAG and its payload's size (``4 W``, :func:`payload_bytes`).

    ``levels[].dag_nodes``, ``dag_nodes``, ``dag_bytes``, ``reduction`` and
    ``bits_per_voxel`` become the SSVDAG's; ``levels[].svdag_nodes``, ``svdag_nodes`` and
    ``svdag_bytes`` keep the plain DAG's (v1 payload bytes); ``symmetry_ratio`` is
    ``dag_bytes / svdag_bytes``; ``encoding`` is ``"ssvdag"``.
    """
    stats = dict(counts)
    stored = sym.level_nodes()
    levels = [
        {**lv, "dag_nodes": n, "svdag_nodes": lv["dag_nodes"]}
        for lv, n in zip(counts["levels"], stored, strict=True)
    ]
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
    dag: DagNodes, grid: Grid, extra: Mapping[str, Any], colors: bytes | None = None
) -> tuple[dict[str, Any], bytes]:
    """The builder's hook: the SSVDAG file of a plain DAG and its statistics.

    Args:
        dag: the plain minimal DAG (the builder's, in canonical order).
        grid: its grid.
        extra: the header keys a plain file would get, with ``"stats"`` the plain DAG's
            ``dag_counts``; the file gets them with ``"stats"`` replaced by
            :func:`symmetric_stats`.
        colors: the build's colour stream (the voxels in depth-first order), or None.

    Returns:
        the statistics written into the header, and the file's bytes.
    """
    ordered = order_for_file(reduce_symmetric(dag, get_context()))
    words, infos = to_payload(ordered)
    stats = symmetric_stats(extra["stats"], dag, ordered, 4 * int(words.shape[0]))
    header_keys = {**extra, "stats": stats}
    voxels = int(stats["voxels"])
    data = _file(ordered, words, infos, voxels=voxels, grid=grid, extra=header_keys, colors=colors)
    return stats, data
