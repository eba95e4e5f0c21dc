"""HashDAG's files: ``*.basic_dag.dag.bin`` and ``*.basic_dag.uncompressed_colors.bin``.

The layout that Careil, Billeter and Eisemann's HashDAG ("Interactively Modifying
Compressed Sparse Voxel Representations", 2020) loads as its *basic DAG*, documented in
``docs/export.md``. All integers little-endian:

``.basic_dag.dag.bin``::

    6 x f64     the grid's box: min x, y, z, then max x, y, z (mesh units)
    u32         levels, D (HashDAG's SCENE_DEPTH: the grid is 2^D a side)
    u64         W, words
    W x u32     the nodes, root at word 0

An interior node is ``1 + popcount(mask)`` words: the node word, then one word index
per child in increasing HashDAG child index ``h = 4 dx + 2 dy + dz`` (svdag's is
``c = dx + 2 dy + 4 dz``). The node word holds the child mask (bit ``h``) in bits 0-7
and, above, the subtree's voxel count; in the *top levels* (those from the root down
to the last level with a subtree of ``2^24`` voxels or more) it holds an index into
the colours file's enclosed-leaves array instead. A leaf is two words (low, high) of a
64-bit mask whose bit for local voxel ``(x, y, z)`` is
``4 x0 + 2 y0 + z0 + 32 x1 + 16 y1 + 8 z1`` (``x = x0 + 2 x1``; svdag's is
``x + 4 y + 16 z``). Node sizes are those of svdag's payload, so every node keeps its
word index: the export rewrites words in place, level by level, never the whole DAG.

``.basic_dag.uncompressed_colors.bin``::

    u32         topLevels, T
    u64         E, enclosed-leaves entries
    E x u64     the voxel counts of the top-level nodes, by their index
    u64         n, colours (= voxels)
    n x u32     r | g << 8 | b << 16 | 0xff << 24, in HashDAG's depth-first order

May import: numpy, :mod:`svdag.dag`, :mod:`svdag.colors`, :mod:`svdag.voxel_order` and
this package's modules.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from svdag.colors import ColorStream
from svdag.dag import DAG
from svdag.export._output import ExportError, Output, Sink, open_output
from svdag.export.walk import leaf_prefix, walk
from svdag.nodes import InteriorLevel, popcount8
from svdag.voxel_order import subtree_counts

__all__ = [
    "COUNT_LIMIT",
    "HASHDAG_ORDER",
    "LEAF_BIT",
    "export_hashdag",
    "export_hashdag_colors",
    "hashdag_bytes",
    "hashdag_colors_bytes",
    "leaf_to_hashdag",
    "mask_to_hashdag",
    "top_levels",
]

COUNT_LIMIT = 1 << 24
"""A node word's count (or index) field holds values below this."""
_SLICE = 1 << 20  # nodes per slice of a level


def _reverse3(c: int) -> int:
    return ((c & 1) << 2) | (c & 2) | ((c >> 2) & 1)


HASHDAG_ORDER = tuple(_reverse3(h) for h in range(8))
"""svdag's child index of HashDAG's child ``h``, for ``h = 0..7`` (its visiting order)."""
_MASK_TABLE = np.array(
    [sum(1 << _reverse3(c) for c in range(8) if (m >> c) & 1) for m in range(256)],
    dtype=np.uint32,
)


def _leaf_bit(b: int) -> int:
    x, y, z = b & 3, (b >> 2) & 3, (b >> 4) & 3
    return 4 * (x & 1) + 2 * (y & 1) + (z & 1) + 16 * (x & 2) + 8 * (y & 2) + 4 * (z & 2)


LEAF_BIT = np.array([_leaf_bit(b) for b in range(64)], dtype=np.int64)
"""(64,): HashDAG's leaf bit of svdag's leaf bit ``b = x + 4 y + 16 z``."""
_OUR_BIT = np.argsort(LEAF_BIT)  # svdag's bit of HashDAG's bit h
# _LEAF_TABLE[p, v]: the HashDAG bits of byte p of an svdag leaf mask holding v.
_LEAF_TABLE = np.array(
    [
        [sum(1 << int(LEAF_BIT[8 * p + i]) for i in range(8) if (v >> i) & 1) for v in range(256)]
        for p in range(8)
    ],
    dtype=np.uint64,
)


def mask_to_hashdag(masks: NDArray[np.uint8]) -> NDArray[np.uint32]:
    """HashDAG's child masks (bit ``h``) of svdag's (bit ``c``), shape as ``masks``."""
    out: NDArray[np.uint32] = _MASK_TABLE[np.asarray(masks, dtype=np.uint8)]
    return out


def leaf_to_hashdag(leaves: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """HashDAG's 64-bit leaf masks of svdag's, shape as ``leaves``."""
    as_bytes = np.ascontiguousarray(leaves, dtype="<u8").view(np.uint8).reshape(-1, 8)
    out = np.zeros(as_bytes.shape[0], dtype=np.uint64)
    for p in range(8):
        out |= _LEAF_TABLE[p][as_bytes[:, p]]
    return out.reshape(np.shape(leaves))


def top_levels(counts: list[NDArray[np.uint64]]) -> int:
    """``T``: levels ``0 .. T - 1`` hold an index, not a count (some subtree there or
    below has ``2^24`` voxels or more).

    Args:
        counts: :func:`svdag.voxel_order.subtree_counts` of the DAG.
    """
    top = 0
    for level, c in enumerate(counts[:-1]):
        if c.size and int(c.max()) >= COUNT_LIMIT:
            top = level + 1
    return top


def hashdag_bytes(dag: DAG) -> int:
    """The size of :func:`export_hashdag`'s file."""
    return 6 * 8 + 4 + 8 + dag.nbytes


def hashdag_colors_bytes(dag: DAG) -> int:
    """The size of :func:`export_hashdag_colors`'s file."""
    counts = subtree_counts(dag.nodes)
    entries = sum(int(c.size) for c in counts[: top_levels(counts)])
    return 4 + 8 + 8 * entries + 8 + 4 * dag.voxels


def _payload(dag: DAG) -> NDArray[np.uint32]:
    data = dag.to_bytes()
    header_bytes = int.from_bytes(data[8:16], "little")
    words = dag.nbytes // 4
    out: NDArray[np.uint32] = np.frombuffer(
        data, dtype="<u4", count=words, offset=16 + header_bytes
    )
    return out


def _node_starts(masks: NDArray[np.uint8]) -> NDArray[np.int64]:
    """(n + 1,) int64: the word of each node within its level, and the level's end."""
    sizes = 1 + popcount8(masks).astype(np.int64)
    starts = np.zeros(masks.shape[0] + 1, dtype=np.int64)
    np.cumsum(sizes, out=starts[1:])
    return starts


def _interior_words(
    lvl: InteriorLevel, words: NDArray[np.uint32], upper: NDArray[np.uint64]
) -> Iterator[NDArray[np.uint32]]:
    """A level's words in HashDAG's layout, in slices.

    Args:
        lvl: the level.
        words: the level's payload words (svdag's layout).
        upper: (n,) the value above each node's mask: its count or its index.
    """
    starts = _node_starts(lvl.masks)
    for a in range(0, lvl.nodes, _SLICE):
        b = min(a + _SLICE, lvl.nodes)
        lo, hi = int(starts[a]), int(starts[b])
        seg = words[lo:hi].copy()
        local = starts[a:b] - lo
        is_mask = np.zeros(hi - lo, dtype=bool)
        is_mask[local] = True
        masks = lvl.masks[a:b]
        seg[local] = (upper[a:b].astype(np.uint32) << np.uint32(8)) | mask_to_hashdag(masks)
        # Each pointer's node and child index, node-major and c ascending (svdag's order).
        present = ((masks[:, None].astype(np.int64) >> np.arange(8)) & 1).astype(bool)
        owner, child = np.nonzero(present)
        rev = np.array(HASHDAG_ORDER, dtype=np.int64)[child]
        order = np.argsort(owner * 8 + rev, kind="stable")
        seg[~is_mask] = seg[~is_mask][order]
        yield seg


def _node_uppers(counts: list[NDArray[np.uint64]], top: int) -> list[NDArray[np.uint64]]:
    """Per interior level, what goes above each node's mask: an index in the top levels,
    the subtree's voxel count below them."""
    uppers: list[NDArray[np.uint64]] = []
    index = 0
    for level, c in enumerate(counts[:-1]):
        if level < top:
            uppers.append(np.arange(index, index + c.size, dtype=np.uint64))
            index += int(c.size)
        else:
            uppers.append(c)
    if index > COUNT_LIMIT:
        raise ExportError(
            f"the top {top} levels hold {index} nodes; HashDAG's 24-bit index holds {COUNT_LIMIT}"
        )
    return uppers


def export_hashdag(dag: DAG, out: Output, *, limit: int | None = None) -> None:
    """Write ``dag`` as HashDAG's ``.basic_dag.dag.bin`` (module docstring).

    Args:
        dag: the DAG.
        out: a path or a binary file.
        limit: most bytes to write (:class:`~svdag.export.ExportTooLarge` above).

    Raises:
        ExportError: the top levels hold more nodes than a 24-bit index can name.
    """
    nodes = dag.nodes
    counts = subtree_counts(nodes)
    uppers = _node_uppers(counts, top_levels(counts))
    words = _payload(dag)
    grid = dag.grid
    lo = np.asarray(grid.origin, dtype=np.float64)
    hi = lo + grid.voxel_size * dag.resolution
    with open_output(out, limit) as sink:
        sink.write(struct.pack("<6d", *lo.tolist(), *hi.tolist()))
        sink.write(struct.pack("<IQ", dag.depth, words.shape[0]))
        for info, lvl, upper in zip(dag.levels, nodes.interior, uppers, strict=False):
            level_words = words[info.offset : info.offset + info.words]
            for seg in _interior_words(lvl, level_words, upper):
                sink.write(seg.astype("<u4").tobytes())
        _write_leaves(sink, nodes.leaves)


def _write_leaves(sink: Sink, leaves: NDArray[np.uint64]) -> None:
    for a in range(0, leaves.shape[0], _SLICE):
        sink.write(leaf_to_hashdag(leaves[a : a + _SLICE]).astype("<u8").tobytes())


def export_hashdag_colors(dag: DAG, out: Output, *, limit: int | None = None) -> None:
    """Write ``dag``'s colours as HashDAG's ``.basic_dag.uncompressed_colors.bin``.

    Raises:
        ExportError: the DAG has no colours.
    """
    stream_bytes = dag.color_stream if getattr(dag, "has_colors", False) else None
    if stream_bytes is None:
        raise ExportError("this DAG has no colours: there is no colours file to write")
    stream = ColorStream.parse(stream_bytes)
    counts = subtree_counts(dag.nodes)
    top = top_levels(counts)
    with open_output(out, limit) as sink:
        enclosed = counts[:top]
        entries = sum(int(c.size) for c in enclosed)
        sink.write(struct.pack("<IQ", top, entries))
        for c in enclosed:
            sink.write(c.astype("<u8").tobytes())
        sink.write(struct.pack("<Q", dag.voxels))
        for index in hashdag_voxel_order(dag):
            rgb = stream.colors_at(index).astype(np.uint32)
            packed = rgb[:, 0] | (rgb[:, 1] << 8) | (rgb[:, 2] << 16) | np.uint32(0xFF000000)
            sink.write(packed.astype("<u4").tobytes())


def hashdag_voxel_order(dag: DAG, max_nodes: int = 1 << 14) -> Iterator[NDArray[np.int64]]:
    """svdag's depth-first index of every set voxel, in HashDAG's depth-first order
    (children by ``h``, leaf voxels by HashDAG's bit), in chunks.

    Yields:
        (k,) int64 voxel indices; over all chunks, each set voxel once.
    """
    for piece in walk(dag.nodes, order=HASHDAG_ORDER, with_base=True, max_nodes=max_nodes):
        assert piece.base is not None
        bits, below = leaf_prefix(dag.nodes.leaves[piece.node])
        # Columns in HashDAG's bit order: each leaf's voxels as HashDAG reads them.
        bits, below = bits[:, _OUR_BIT], below[:, _OUR_BIT]
        index = piece.base.astype(np.int64)[:, None] + below
        yield index[bits]
