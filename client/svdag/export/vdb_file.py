"""OpenVDB files written directly: a DAG's ``BoolGrid`` and ``Vec3SGrid`` as OpenVDB 10
writes them (file format 224), without OpenVDB.

OpenVDB's Python module has no bulk setter of sparse blocks: ``copyFromArray`` prunes
the whole tree on every call, so building a grid block by block costs time quadratic in
its size (depth 13 did not finish in half an hour). The file format is plain, so the
grids are written here in one pass over the DAG, in chunks, with numpy:

- the file header (magic, format 224, library 10.0, a UUID), no file metadata, the grid
  count; then per grid its descriptor (name, tree type, no instance parent, the stream
  positions of its data, its buffers and its end), its compression flags (``active
  values`` only: no zip or blosc), its metadata (the ``file_*`` statistics OpenVDB adds,
  ``name`` and svdag's keys), its transform (``UniformScaleTranslateMap``), its
  topology and its leaf buffers;
- the tree is OpenVDB's standard 5-4-3 tree: a root table of 4096^3 nodes (keyed by
  origin, written in the order of ``(x, y, z)``), 128^3 nodes, 8^3 leaves. Each internal
  node: its child mask, its value mask (active tiles), one metadata byte 0 ("inactive
  values are the background") and the values of its active tiles; then its children
  in the order of their index ``x << 2n | y << n | z``. A bool leaf's topology is its
  value mask; its buffer the mask, its origin and its values (the mask again: true
  exactly where active). A ``Vec3s`` leaf's buffer is its mask, the metadata byte and
  the values of its active voxels, float32 ``(r, g, b)`` in index order;
- a full subtree of 8^3 voxels or more (bool grid only) is a tile at the level that
  holds it: a 128^3 node's value for 8^3 to 64^3, a 4096^3 node's for 128^3 to 2048^3,
  a root tile for a full 4096^3 node.

Memory: one 4096^3 node's leaves at a time (about 200 bytes a leaf). The leaf buffers
follow all the topology in the file, so they are written to a temporary file beside
the output as the walk goes and copied after it.

May import: numpy, :mod:`svdag.dag`, :mod:`svdag.colors`, :mod:`svdag.nodes` and this
package's :mod:`~svdag.export.walk` and :mod:`~svdag.export._output`.
"""

from __future__ import annotations

import struct
import tempfile
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from svdag.colors import ColorStream
from svdag.dag import DAG
from svdag.export._output import ExportError, ExportTooLarge
from svdag.export.walk import Piece, Walk, leaf_prefix, subtrees_at, voxel_count
from svdag.nodes import DagNodes

__all__ = ["FILE_VERSION", "write_vdb"]

FILE_VERSION = 224
"""OpenVDB's file format version written (OpenVDB 10's; 11 and 12 read it)."""
_LIBRARY = (10, 0)
_MAGIC = 0x56444220
_ACTIVE_MASK = 0x2  # io::COMPRESS_ACTIVE_MASK: only active values are stored
_ROOT_LOG2, _NODE_LOG2, _LEAF_LOG2 = 12, 7, 3  # log2 sides of a 5-4-3 tree's nodes
_MAP = "UniformScaleTranslateMap"
MetaValue = int | np.int64 | str | tuple[int, int, int]
"""A metadata value: ``int32`` (``int64`` when it does not fit, or given as ``np.int64``),
``string`` or ``vec3i``."""


def _vdb_order() -> NDArray[np.int64]:
    """(512,): for VDB leaf bit ``n = x << 6 | y << 3 | z`` of an 8^3 block, its index
    ``64 c + b`` among the block's eight svdag leaves (``c = dx + 2 dy + 4 dz``, bit
    ``b = x + 4 y + 16 z`` of the 4^3 leaf)."""
    n = np.arange(512)
    x, y, z = n >> 6, (n >> 3) & 7, n & 7
    c = (x >> 2) + 2 * (y >> 2) + 4 * (z >> 2)
    out: NDArray[np.int64] = 64 * c + (x & 3) + 4 * (y & 3) + 16 * (z & 3)
    return out


def _spread() -> NDArray[np.uint64]:
    """(65536,): a 16-bit value's bit ``s`` moved to bit ``4 s``."""
    v = np.arange(1 << 16, dtype=np.uint64)
    out = np.zeros(1 << 16, dtype=np.uint64)
    for s in range(16):
        out |= ((v >> np.uint64(s)) & np.uint64(1)) << np.uint64(4 * s)
    return out


def _byte_sources() -> NDArray[np.int64]:
    """(64,): for VDB mask byte ``x << 3 | y`` (its bits: ``z``), the index ``16 c + s`` of
    its column among a block's four column sets (``c = dx + 2 dy``, ``s = x + 4 y`` in
    the 4^3 leaf)."""
    j = np.arange(64)
    x, y = j >> 3, j & 7
    out: NDArray[np.int64] = 16 * ((x >> 2) + 2 * (y >> 2)) + (x & 3) + 4 * (y & 3)
    return out


_ORDER = _vdb_order()
_SPREAD = _spread()
_BYTES = _byte_sources()


def vdb_masks(masks: NDArray[np.uint64]) -> NDArray[np.uint8]:
    """(m, 64) uint8 VDB leaf value masks of (m, 8) 8^3 blocks of svdag leaf masks.

    A 4^3 leaf's bit ``x + 4 y + 16 z`` is bit ``16 z + s`` (``s = x + 4 y``): its four
    16-bit planes of ``z`` are spread so that column ``s`` becomes nibble ``s`` (bit
    ``4 s + z``); a VDB mask byte ``x << 3 | y`` is one column of 8 voxels along ``z``,
    the nibble of the leaf at ``dz = 0`` then the one at ``dz = 1``.
    """
    m = masks.shape[0]
    t = np.zeros(masks.shape, dtype=np.uint64)
    for z in range(4):
        plane = ((masks >> np.uint64(16 * z)) & np.uint64(0xFFFF)).astype(np.intp)
        t |= _SPREAD[plane] << np.uint64(z)
    b = t.astype("<u8").view(np.uint8).reshape(m, 8, 8)  # byte q: columns 2q and 2q + 1
    low, high = b[:, :4], b[:, 4:]  # leaves dz = 0 and dz = 1 of each (dx, dy)
    even = (low & 0x0F) | (high << 4)
    odd = (low >> 4) | (high & 0xF0)
    columns = np.stack([even, odd], axis=-1).reshape(m, 64)  # [16 c + s]
    return np.take(columns, _BYTES, axis=1)


@dataclass(frozen=True)
class _Kind:
    """One grid's value type: the tree's type name, the background, a tile's value."""

    tree: str
    background: bytes
    tile: bytes


BOOL = _Kind("Tree_bool_5_4_3", b"\x00", b"\x01")
VEC3S = _Kind("Tree_vec3s_5_4_3", bytes(12), bytes(12))


def _string(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def _meta_entry(name: str, value: MetaValue) -> bytes:
    if isinstance(value, str):
        kind, data = "string", value.encode()
    elif isinstance(value, tuple):
        kind, data = "vec3i", struct.pack("<3i", *value)
    elif not isinstance(value, np.int64) and -(2**31) <= value < 2**31:
        kind, data = "int32", struct.pack("<i", value)
    else:
        kind, data = "int64", struct.pack("<q", value)
    return _string(name) + _string(kind) + struct.pack("<I", len(data)) + data


def _transform(origin: tuple[float, float, float], size: float) -> bytes:
    """The map putting VDB index ``(i, j, k)`` at the centre of svdag's voxel ``(i, j, k)``."""
    shift = [float(c) + 0.5 * size for c in origin]
    rows = (shift, [size] * 3, [size] * 3, [1 / size] * 3, [1 / size**2] * 3, [0.5 / size] * 3)
    return _string(_MAP) + struct.pack("<18d", *(v for row in rows for v in row))


def _mask(bits: NDArray[np.int64], count: int) -> bytes:
    """A node mask of ``count`` bits with ``bits`` on (OpenVDB's little-endian words)."""
    on = np.zeros(count, dtype=bool)
    on[bits] = True
    return np.packbits(on, bitorder="little").tobytes()


def _index(origins: NDArray[np.int64], log2: int, child_log2: int) -> NDArray[np.int64]:
    """Each origin's child index in the node of side ``2^log2`` that holds it."""
    n = log2 - child_log2
    cell = (origins >> child_log2) & ((1 << n) - 1)
    return (cell[:, 0] << (2 * n)) | (cell[:, 1] << n) | cell[:, 2]


class _Output:
    """The file being written: bytes counted against ``limit``, and patched in place."""

    def __init__(self, f: BinaryIO, limit: int | None) -> None:
        self.f, self.limit = f, limit

    def write(self, data: bytes | memoryview) -> None:
        self.reserve(len(data))
        self.f.write(data)

    def reserve(self, size: int) -> None:
        """Refuse to go on when ``size`` more bytes would pass the limit."""
        if self.limit is not None and self.f.tell() + size > self.limit:
            raise ExportTooLarge(f"the VDB file is larger than the limit of {self.limit} bytes")

    def tell(self) -> int:
        return self.f.tell()

    def patch(self, at: int, data: bytes) -> None:
        end = self.f.tell()
        self.f.seek(at)
        self.f.write(data)
        self.f.seek(end)


@dataclass
class _Leaves:
    """The 8^3 blocks of one 4096^3 node, sorted by VDB order.

    Attributes:
        origin: (m, 3) int64, each block's minimum voxel.
        mask: (m, 64) uint8, each block's VDB value mask.
        colors: float32 ``(r, g, b)`` of the active voxels, leaf by leaf in bit order,
            or None.
    """

    origin: NDArray[np.int64]
    mask: NDArray[np.uint8]
    colors: NDArray[np.float32] | None


@dataclass
class _Node:
    """One 4096^3 node of the root: its leaves and its tiles of 8^3 and of 128^3."""

    origin: tuple[int, int, int]
    leaves: _Leaves
    tiles8: NDArray[np.int64]
    tiles128: NDArray[np.int64]


class _Box:
    """The bounding box of the active voxels seen so far."""

    def __init__(self) -> None:
        self.lo = np.full(3, np.iinfo(np.int64).max)
        self.hi = np.full(3, -1)

    def add(self, lo: NDArray[np.int64], hi: NDArray[np.int64]) -> None:
        """``lo``, ``hi``: (k, 3) inclusive corners."""
        if lo.shape[0]:
            self.lo = np.minimum(self.lo, lo.min(axis=0))
            self.hi = np.maximum(self.hi, hi.max(axis=0))

    def corners(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        if self.hi[0] < 0:
            return (0, 0, 0), (0, 0, 0)
        lo, hi = self.lo.tolist(), self.hi.tolist()
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


class _GridWriter:
    """Writes one grid of ``dag`` (module docstring)."""

    def __init__(self, dag: DAG, kind: _Kind, deadline: float | None) -> None:
        self.dag, self.kind, self.deadline = dag, kind, deadline
        self.nodes: DagNodes = dag.nodes
        stream = dag.color_stream if kind is VEC3S else None
        self.stream = ColorStream.parse(stream) if stream else None
        self.box = _Box()
        self.voxels = 0
        tiles_from = _LEAF_LOG2 if kind is BOOL else None
        self.walk = Walk(self.nodes, tiles_from=tiles_from, with_base=self.stream is not None)

    def regions(self) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """The root's non-empty 4096^3 regions, sorted by origin, and which are full."""
        depth = self.nodes.depth
        if depth < _ROOT_LOG2:
            empty = self.dag.voxels == 0
            return np.zeros((0 if empty else 1, 3), np.int64), np.zeros(0 if empty else 1, bool)
        level = depth - _ROOT_LOG2
        pos, node = subtrees_at(self.nodes, level)
        flags = self.walk.full
        full = flags[level][node] if flags is not None else np.zeros(len(node), bool)
        order = np.lexsort((pos[:, 2], pos[:, 1], pos[:, 0]))
        return pos[order] << _ROOT_LOG2, full[order]

    def node(self, origin: NDArray[np.int64]) -> _Node:
        """The leaves and tiles of the 4096^3 node at ``origin``."""
        pieces: list[Piece] = []
        tiles8: list[NDArray[np.int64]] = []
        tiles128: list[NDArray[np.int64]] = []
        box = (origin.tolist(), (origin + (1 << _ROOT_LOG2)).tolist())
        for piece in self.walk.pieces(box=box):
            self._check_time()
            if not piece.full:
                pieces.append(piece)
                continue
            side = 1 << (self.nodes.depth - piece.level)
            self.box.add(piece.origin, piece.origin + side - 1)
            self.voxels += side**3 * piece.origin.shape[0]
            step = _NODE_LOG2 if side >= 1 << _NODE_LOG2 else _LEAF_LOG2
            (tiles128 if step == _NODE_LOG2 else tiles8).append(
                _cubes(piece.origin, side, 1 << step)
            )
        leaves = self._leaves(pieces)
        x, y, z = origin.tolist()
        return _Node((x, y, z), leaves, _cat(tiles8), _cat(tiles128))

    def _leaves(self, pieces: list[Piece]) -> _Leaves:
        """The pieces' leaves as VDB leaves (sorted), their masks and colours."""
        origins, masks = [], []
        colors: list[tuple[NDArray[np.uint8], NDArray[np.bool_]]] = []
        for piece in pieces:
            corner, block_masks, rows = blocks_of(self.nodes, piece)
            mask = vdb_masks(block_masks)
            origins.append(corner)
            masks.append(mask)
            self.voxels += voxel_count(block_masks.reshape(-1))
            self.box.add(*_occupied(corner, mask))
            if self.stream is not None:
                bits = np.unpackbits(mask, axis=1, bitorder="little").astype(bool)
                block_rgb = block_colors(self.stream, piece, block_masks, rows)
                in_order = np.take(block_rgb.reshape(-1, 512, 3), _ORDER, axis=1)
                colors.append((in_order[bits], bits))
        if not origins:
            return _Leaves(np.zeros((0, 3), np.int64), np.zeros((0, 64), np.uint8), None)
        origin, mask = np.concatenate(origins), np.concatenate(masks)
        key: NDArray[np.int64] = (_index(origin, _ROOT_LOG2, _NODE_LOG2) << 12) | _index(
            origin, _NODE_LOG2, _LEAF_LOG2
        )
        order = np.argsort(key, kind="stable")
        rgb = _sorted_colors(colors, order) if colors else None
        return _Leaves(origin[order], mask[order], rgb)

    def _check_time(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise ExportError("the VDB export took longer than its time limit")

    def topology(self, node: _Node) -> Iterator[bytes]:
        """A 4096^3 node's topology: its masks and tile values, then its children's."""
        leaves = node.leaves
        n4_leaf = _index(leaves.origin, _ROOT_LOG2, _NODE_LOG2)
        tile_index = _index(node.tiles8, _ROOT_LOG2, _NODE_LOG2)
        tile_order = np.argsort(tile_index, kind="stable")
        n4_tile8, tiles8 = tile_index[tile_order], node.tiles8[tile_order]
        children = np.union1d(n4_leaf, n4_tile8)
        active = np.sort(_index(node.tiles128, _ROOT_LOG2, _NODE_LOG2))
        count = 1 << (3 * (_ROOT_LOG2 - _NODE_LOG2))
        yield _mask(children, count) + _mask(active, count) + b"\x00" + self.kind.tile * active.size
        leaf_at = np.searchsorted(n4_leaf, children, side="left")
        leaf_end = np.searchsorted(n4_leaf, children, side="right")
        tile_at = np.searchsorted(n4_tile8, children, side="left")
        tile_end = np.searchsorted(n4_tile8, children, side="right")
        count = 1 << (3 * (_NODE_LOG2 - _LEAF_LOG2))
        for a, b, ta, tb in zip(
            leaf_at.tolist(), leaf_end.tolist(), tile_at.tolist(), tile_end.tolist(), strict=True
        ):
            inner = _index(leaves.origin[a:b], _NODE_LOG2, _LEAF_LOG2)
            tiles = np.sort(_index(tiles8[ta:tb], _NODE_LOG2, _LEAF_LOG2))
            head = _mask(inner, count) + _mask(tiles, count) + b"\x00" + self.kind.tile * tiles.size
            yield head + leaves.mask[a:b].tobytes()

    def buffers(self, node: _Node) -> bytes:
        """A 4096^3 node's leaf buffers, in the order of its topology."""
        leaves = node.leaves
        m = leaves.origin.shape[0]
        if self.kind is BOOL:
            out = np.empty((m, 140), dtype=np.uint8)
            out[:, :64] = leaves.mask
            out[:, 64:76] = leaves.origin.astype("<i4").view(np.uint8).reshape(m, 12)
            out[:, 76:] = leaves.mask
            return out.tobytes()
        assert leaves.colors is not None
        return _color_buffers(leaves.mask, leaves.colors)


def _occupied(
    corner: NDArray[np.int64], mask: NDArray[np.uint8]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per block, the inclusive corners of the box of its active voxels (VDB masks)."""
    rows = mask.reshape(-1, 8, 8) != 0  # [x][y]: the column along z is not empty
    along_z = np.bitwise_or.reduce(mask, axis=1)
    z_bits = np.unpackbits(along_z[:, None], axis=1, bitorder="little").astype(bool)
    lo, hi = np.empty_like(corner), np.empty_like(corner)
    for axis, profile in enumerate((rows.any(axis=2), rows.any(axis=1), z_bits)):
        lo[:, axis] = corner[:, axis] + profile.argmax(axis=1)
        hi[:, axis] = corner[:, axis] + 7 - profile[:, ::-1].argmax(axis=1)
    return lo, hi


def _cubes(origin: NDArray[np.int64], side: int, step: int) -> NDArray[np.int64]:
    """The origins of the ``step``-sided cubes that tile cubes of ``side`` at ``origin``."""
    k = np.arange(0, side, step, dtype=np.int64)
    offsets = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    return (origin[:, None, :] + offsets[None, :, :]).reshape(-1, 3)


def _cat(parts: list[NDArray[np.int64]]) -> NDArray[np.int64]:
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)


def _sorted_colors(
    colors: list[tuple[NDArray[np.uint8], NDArray[np.bool_]]], order: NDArray[np.int64]
) -> NDArray[np.float32]:
    """The active voxels' colours (0-1) leaf by leaf in the leaves' sorted ``order``."""
    values = np.concatenate([rgb for rgb, _ in colors])
    counts = np.concatenate([bits.sum(axis=1) for _, bits in colors]).astype(np.int64)
    starts = np.cumsum(counts) - counts
    picked = counts[order]
    take = np.repeat(starts[order] - (np.cumsum(picked) - picked), picked)
    take += np.arange(take.size)
    out: NDArray[np.float32] = values[take].astype(np.float32) / np.float32(255)
    return out


def _color_buffers(mask: NDArray[np.uint8], colors: NDArray[np.float32]) -> bytes:
    """Vec3s leaf buffers: each leaf's mask, the metadata byte 0, its active values."""
    counts = np.unpackbits(mask, axis=1).sum(axis=1).astype(np.int64)
    sizes = 65 + 12 * counts
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    out = np.zeros(int(sizes.sum()), dtype=np.uint8)
    at = starts[:, None] + np.arange(64)
    out[at] = mask
    value_bytes = np.ascontiguousarray(colors, dtype="<f4").view(np.uint8).reshape(-1)
    first = starts + 65
    value_starts = np.concatenate([[0], np.cumsum(12 * counts)[:-1]])
    shift = np.repeat(first - value_starts, 12 * counts)
    out[shift + np.arange(value_bytes.size)] = value_bytes
    return out.tobytes()


def blocks_of(
    nodes: DagNodes, piece: Piece
) -> tuple[NDArray[np.int64], NDArray[np.uint64], NDArray[np.int64]]:
    """A piece of leaves as 8^3 blocks: their origins, (m, 8) leaf masks (leaf
    ``dx + 2 dy + 4 dz``) and, per leaf, the row of the piece it came from (or -1)."""
    origin = piece.origin
    key = origin >> 3
    starts = np.flatnonzero(np.any(key[1:] != key[:-1], axis=1)) + 1
    group = np.zeros(origin.shape[0], dtype=np.int64)
    group[starts] = 1
    group = np.cumsum(group)
    m = int(group[-1]) + 1
    slot = ((origin >> 2) & 1) @ np.array([1, 2, 4])
    masks = np.zeros((m, 8), dtype=np.uint64)
    masks[group, slot] = nodes.leaves[piece.node]
    rows = np.full((m, 8), -1, dtype=np.int64)
    rows[group, slot] = np.arange(origin.shape[0])
    corner = np.zeros((m, 3), dtype=np.int64)
    corner[group] = key << 3
    return corner, masks, rows


def block_colors(
    stream: ColorStream, piece: Piece, masks: NDArray[np.uint64], rows: NDArray[np.int64]
) -> NDArray[np.uint8]:
    """(m, 8, 64, 3) uint8: each block's voxel colours (0 where a voxel is not set)."""
    assert piece.base is not None
    bits, below = leaf_prefix(masks.reshape(-1))
    base = np.where(rows >= 0, piece.base[np.maximum(rows, 0)].astype(np.int64), 0)
    index = base.reshape(-1, 1) + below
    out = np.zeros((*bits.shape, 3), dtype=np.uint8)
    out[bits] = stream.colors_at(index[bits])
    return out.reshape(masks.shape[0], 8, 64, 3)


def _write_grid(
    out: _Output, spill: BinaryIO, writer: _GridWriter, name: str, meta: Mapping[str, MetaValue]
) -> None:
    """One grid: descriptor, compression, metadata, transform, topology, buffers."""
    out.write(_string(name) + _string(writer.kind.tree) + _string(""))
    positions = out.tell()
    out.write(bytes(24))
    grid_pos = out.tell()
    out.write(struct.pack("<I", _ACTIVE_MASK))
    entries = dict(meta)
    entries.update(name=name, file_compression="active values")
    entries.update(file_bbox_min=(0, 0, 0), file_bbox_max=(0, 0, 0), file_voxel_count=np.int64(0))
    out.write(struct.pack("<i", len(entries)))
    patch_at: dict[str, int] = {}
    for key in sorted(entries):
        entry = _meta_entry(key, entries[key])
        patch_at[key] = out.tell() + len(entry) - (8 if key == "file_voxel_count" else 12)
        out.write(entry)
    grid = writer.dag.grid
    out.write(_transform(grid.origin, float(grid.voxel_size)))
    _write_tree(out, spill, writer)
    lo, hi = writer.box.corners()
    out.patch(patch_at["file_bbox_min"], struct.pack("<3i", *lo))
    out.patch(patch_at["file_bbox_max"], struct.pack("<3i", *hi))
    out.patch(patch_at["file_voxel_count"], struct.pack("<q", writer.voxels))
    block_pos = out.tell()
    spill.seek(0)
    while chunk := spill.read(1 << 24):
        out.write(chunk)
    out.patch(positions, struct.pack("<3q", grid_pos, block_pos, out.tell()))


def _write_tree(out: _Output, spill: BinaryIO, writer: _GridWriter) -> None:
    """The tree's topology to ``out``, its leaf buffers to ``spill``."""
    origins, full = writer.regions()
    out.write(struct.pack("<i", 1))  # buffer count
    out.write(writer.kind.background)
    out.write(struct.pack("<II", int(full.sum()), int((~full).sum())))
    side = 1 << _ROOT_LOG2
    for origin in origins[full]:
        out.write(struct.pack("<3i", *origin.tolist()) + writer.kind.tile + b"\x01")
        writer.box.add(origin[None, :], origin[None, :] + side - 1)
        writer.voxels += side**3
    for origin in origins[~full]:
        node = writer.node(origin)
        out.write(struct.pack("<3i", *node.origin))
        for part in writer.topology(node):
            out.write(part)
        spill.write(writer.buffers(node))
        out.reserve(spill.tell())  # the buffers are copied after the topology


def write_vdb(
    dag: DAG,
    f: BinaryIO,
    *,
    name: str,
    metadata: Mapping[str, MetaValue],
    limit: int | None = None,
    timeout: float | None = None,
) -> None:
    """Write ``dag`` to ``f`` (seekable, at its start) as a ``.vdb`` file: a ``BoolGrid``
    ``name`` and, when the DAG has colours, a ``Vec3SGrid`` ``color`` (module docstring).

    Args:
        dag: the DAG.
        f: a seekable binary file, empty.
        name: the bool grid's name.
        metadata: more metadata of the bool grid (ints, strings, 3-tuples of ints).
        limit: most bytes of the file.
        timeout: most seconds (None: no limit).

    Raises:
        ExportTooLarge: the file would be larger than ``limit``.
        ExportError: it took longer than ``timeout``.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    out = _Output(f, limit)
    colored = bool(getattr(dag, "has_colors", False)) and bool(dag.color_stream)
    grids = [(BOOL, name, metadata)] + ([(VEC3S, "color", {})] if colored else [])
    out.write(struct.pack("<qIII", _MAGIC, FILE_VERSION, *_LIBRARY) + b"\x01")
    out.write(str(uuid.uuid4()).encode() + struct.pack("<ii", 0, len(grids)))
    folder = getattr(f, "name", None)
    where = None if not isinstance(folder, str) else _folder_of(folder)
    for kind, grid_name, meta in grids:
        with tempfile.TemporaryFile(dir=where) as spill:
            _write_grid(out, spill, _GridWriter(dag, kind, deadline), grid_name, meta)


def _folder_of(path: str) -> str | None:
    parent = Path(path).parent
    return str(parent) if parent.is_dir() else None
