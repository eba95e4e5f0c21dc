"""The device layout of a ``.svdag`` payload, and the DAGs on the OpenCL device.

The kernels (``opencl/svdag_opencl/dag.h``) read the file's payload (docs/format.md)
with one change made at upload (:func:`pack_words`): every child pointer carries its
child's 8-bit mask in its top byte, so that a descent is one dependent load rather
than two, and the nodes below the root lose their mask words. Payloads of ``2^24``
words or more do not leave room for it: they are uploaded as they are and traced by
the kernels built with ``-DTRACE_UNPACKED``. A DAG is uploaded once: :func:`load_dag`
keeps a small per-process cache of payloads already on the device, keyed by the
payload's content (depth, word count, CRC-32 and Adler-32) and the layout, with the
box of their set voxels (:func:`occupied_box`): the kernels trace a ray only where it
crosses that box.
"""

from __future__ import annotations

import mmap
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import LEAF_DEPTH, PACKED_INDEX_BITS, TRACE_MAX_DEPTH
from svdag_opencl.device import get_context

from svdag.colors import RAW_BITS, RAW_MODE, ColorStream, record_bits
from svdag.format import SvdagFile, decode, popcount8, popcount64, require_plain
from svdag.grid import Grid
from svdag.ssvdag import is_ssvdag

MAX_DEPTH = TRACE_MAX_DEPTH  # integer plane coordinates stay exact in float32 (2^24)
CACHE_ENTRIES = 8
CACHE_BYTES = 2 << 30
HUGE_PAGE = 1 << 21  # bytes: the alignment of the DAG's device words on CPU devices
PACKED_WORDS = 1 << PACKED_INDEX_BITS  # packed pointers hold word indices below this
UNPACKED_OPTIONS = ("-DTRACE_UNPACKED",)
_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)
# Child masks of the lower and the upper half of a node along each axis (child
# index bit a set: the upper half along a).
HALVES = tuple(
    tuple(sum(1 << c for c in range(8) if (c >> a) & 1 == upper) for upper in (0, 1))
    for a in range(3)
)
# Leaf mask bits (x + 4 y + 16 z) of the voxels at coordinate v (0..3) along each axis.
LEAF_PLANES = tuple(
    tuple(
        sum(
            1 << (x + 4 * y + 16 * z)
            for x in range(4)
            for y in range(4)
            for z in range(4)
            if (x, y, z)[a] == v
        )
        for v in range(4)
    )
    for a in range(3)
)

DagSource = bytes | bytearray | memoryview | SvdagFile
Box = tuple[tuple[int, int, int], tuple[int, int, int]]  # voxels lo <= (i, j, k) < hi
PointerLevels = list[tuple[int, NDArray[np.int64], NDArray[np.int64]]]  # of pointer_levels
GROUP_LOG2 = 6  # voxels a group of the colour stream's group table: 2^GROUP_LOG2
COLOR_OPTIONS = ("-DTRACE_COLORS", f"-DSVCC_GROUP_LOG2={GROUP_LOG2}")
WIDE_COUNT = 1 << 32  # a level with a node of this many voxels has ulong sibling prefixes
PREFIX_LEVELS = TRACE_MAX_DEPTH - LEAF_DEPTH  # interior levels, at most (colors.h)
TOP_LEVELS = 4  # levels the lane index walk takes from a table (8^4 cells, 32 KiB)
_MAX_VOXELS = 2.0**63  # (uint64 sums of counts stay exact below this)


@dataclass(frozen=True)
class DeviceColors:
    """What the colour tracers (``-DTRACE_COLORS``, ``opencl/svdag_opencl/colors.h``) read
    beside a DAG's words to find a hit's colour.

    Attributes:
        prefixes: uint32 words on the device: for each child pointer of the levels
            from ``wide_levels`` down, the voxels of its node's children before it (its
            sibling prefix, :func:`sibling_prefixes`), level by level in 1, 2 or 4
            bytes (:func:`level_prefixes`).
        prefix64: uint64 on the device, the same for the top ``wide_levels`` levels
            (where a node can hold ``2^32`` voxels or more; at least one entry).
        wide_levels: levels, from the root, whose prefixes are in ``prefix64``.
        stream: the SVCC stream (:mod:`svdag.colors`) on the device, as little-endian
            uint32 words and two zero words.
        count: voxels (colours) of the stream.
        max_error: the stream's ``E``.
        table_bytes: of those words, the bytes of the table built at load time after
            the stream (:func:`block_table` or :func:`group_table`).
    """

    prefixes: Any  # pyopencl.Buffer
    prefix64: Any
    wide_levels: int
    stream: Any
    count: int
    max_error: int
    table_bytes: int = 0

    @property
    def nbytes(self) -> int:
        return int(self.prefixes.size) + int(self.prefix64.size) + int(self.stream.size)


@dataclass(frozen=True)
class DeviceDag:
    """A DAG whose payload is on the OpenCL device.

    Attributes:
        grid: depth and placement, from the file's header.
        words: the payload, ``payload_words`` uint32 on the device (shared by every
            file with the same payload), packed by :func:`pack_words` when ``packed``.
        payload_words: ``W``.
        voxels: number of set voxels (from the header).
        box: :func:`occupied_box` of the payload, ``(lo, hi)``: the kernels trace each
            ray only where it crosses that box.
        packed: whether ``words`` holds packed child pointers (else the kernels need
            :attr:`build_options`).
        colors: what the colour tracers read (``None``: the DAG has no colours).
        program: the OpenCL program whose tracers read these words (``trace``; an
            SSVDAG's: :mod:`svdag_service.tracer.ssvdag_layout`).
    """

    grid: Grid
    words: Any  # pyopencl.Buffer
    payload_words: int
    voxels: int
    box: Box
    packed: bool = True
    colors: DeviceColors | None = None
    program: str = "trace"

    @property
    def depth(self) -> int:
        return self.grid.depth

    @property
    def has_colors(self) -> bool:
        return self.colors is not None

    @property
    def build_options(self) -> tuple[str, ...]:
        """OpenCL build options of ``opencl/svdag_opencl/trace.cl`` for this layout."""
        return () if self.packed else UNPACKED_OPTIONS

    def color_options(self) -> tuple[str, ...]:
        """Build options of the tracers that also return colours (:attr:`colors`).

        Raises:
            ValueError: the DAG has no colours.
        """
        if self.colors is None:
            raise ValueError("this DAG has no colours")
        return (*self.build_options, *COLOR_OPTIONS)


@dataclass(frozen=True)
class _Entry:
    """A cached upload: the words, their box, and the colour data (if any)."""

    words: Any
    box: Box
    colors: DeviceColors | None

    @property
    def nbytes(self) -> int:
        return int(self.words.size) + (0 if self.colors is None else self.colors.nbytes)


_cache: OrderedDict[tuple[int, ...], _Entry] = OrderedDict()
_cache_lock = threading.Lock()


def _payload_key(words: NDArray[np.uint32], depth: int, crc: int | None) -> tuple[int, ...]:
    raw = np.ascontiguousarray(words, dtype="<u4").tobytes()
    return (depth, int(words.shape[0]), zlib.crc32(raw) if crc is None else crc, zlib.adler32(raw))


def leaf_blocks(lo: NDArray[np.uint32], hi: NDArray[np.uint32]) -> NDArray[np.uint32]:
    """Block masks of leaves (``words lo | hi << 32``): bit ``c = bx | by << 1 | bz << 2``
    set when the 2x2x2 block at ``(2 bx, 2 by, 2 bz)`` holds a set voxel."""
    blocks = np.zeros(lo.shape, dtype=np.uint32)
    for c in range(8):
        word = hi if c & 4 else lo
        shift = 2 * (c & 1) + 8 * ((c >> 1) & 1)
        blocks |= (((word >> np.uint32(shift)) & np.uint32(0x330033)) != 0).astype(
            np.uint32
        ) << np.uint32(c)
    return blocks


def pointer_levels(
    words: NDArray[np.uint32], depth: int
) -> Iterator[tuple[int, NDArray[np.int64], NDArray[np.int64]]]:
    """Every child pointer of a payload, level by level from the root down.

    Yields ``(level, slots, targets)``: the word indices of the pointers of the
    interior nodes of ``level`` and the word indices they point to. Checks, on the
    way, everything the kernels rely on to stay inside the payload: each node
    reached lies within it (its mask word and pointers, or a leaf's two words) and
    each interior mask uses bits 0-7 only.

    Raises:
        ValueError: a node reached lies outside the payload or has a bad mask.
    """
    n = int(words.shape[0])
    starts = np.zeros(1, dtype=np.int64)  # word indices of the nodes of `level`
    for level in range(depth - LEAF_DEPTH):
        masks = words[starts]
        if np.any(masks >> np.uint32(8)):
            raise ValueError(f"level {level}: a child mask uses bits 8-31")
        counts = _POPCOUNT8[masks & 0xFF]
        if np.any(starts + counts >= n):
            raise ValueError(f"level {level}: a node runs past the payload's {n} words")
        total = int(counts.sum())
        if total == 0:
            return
        # Pointer slots: node start + 1 + rank, for every present child.
        first = np.repeat(np.cumsum(counts) - counts, counts)
        slots = np.repeat(starts, counts) + 1 + (np.arange(total) - first)
        ptrs = words[slots].astype(np.int64)
        last = 2 if level + 1 == depth - LEAF_DEPTH else 1  # a leaf is two words
        if np.any(ptrs > n - last):
            raise ValueError(f"level {level}: a pointer points past the payload's {n} words")
        yield level, slots, ptrs
        starts = np.unique(ptrs)
    if depth > LEAF_DEPTH and starts.size and int(starts.max()) > n - 2:
        raise ValueError(f"a leaf runs past the payload's {n} words")


def occupied_box(words: NDArray[np.uint32], depth: int) -> Box:
    """The smallest box of voxels that holds every set voxel of a payload.

    Returns:
        ``(lo, hi)``: per axis the lowest coordinate of a set voxel and one more than
        the highest (voxels ``lo <= (i, j, k) < hi``); ``((0, 0, 0), (0, 0, 0))`` for
        an empty grid.
    """
    w = np.asarray(words, dtype=np.uint32)
    empty = w.size < 2 or (w[0] == 0 and (depth > LEAF_DEPTH or w[1] == 0))
    if empty:
        return (0, 0, 0), (0, 0, 0)
    lo = tuple(_extreme(w, depth, a, upper=False) for a in range(3))
    hi = tuple(_extreme(w, depth, a, upper=True) + 1 for a in range(3))
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


def _extreme(words: NDArray[np.uint32], depth: int, axis: int, *, upper: bool) -> int:
    """The lowest (``upper``: highest) coordinate along ``axis`` of a set voxel of a
    non-empty payload: from the root down, keeping the nodes that hold it."""
    nodes = np.zeros(1, dtype=np.int64)  # word indices of those nodes at `level`
    coord = 0
    for level in range(depth - LEAF_DEPTH):
        masks = words[nodes].astype(np.int64) & 0xFF
        near, far = HALVES[axis][int(upper)], HALVES[axis][1 - int(upper)]
        side = near if np.any(masks & near) else far
        if side == HALVES[axis][1]:
            coord += 1 << (depth - 1 - level)
        targets = []
        for c in range(8):
            if (side >> c) & 1:
                has = ((masks >> c) & 1) == 1
                slots = nodes[has] + 1 + _POPCOUNT8[masks[has] & ((1 << c) - 1)]
                targets.append(words[slots].astype(np.int64))
        nodes = np.unique(np.concatenate(targets))
    leaves = words[nodes].astype(np.uint64) | (words[nodes + 1].astype(np.uint64) << np.uint64(32))
    for v in (3, 2, 1, 0) if upper else (0, 1, 2, 3):
        if np.any(leaves & np.uint64(LEAF_PLANES[axis][v])):
            return coord + v
    raise AssertionError("a non-empty node with no set voxel")


def pack_words(words: NDArray[np.uint32], depth: int) -> NDArray[np.uint32]:
    """The device layout of a payload: the child masks of the interior nodes move into
    the pointers to them, and out of the nodes.

    Each child pointer becomes ``q | m << 24``, ``m`` the child's mask (an interior
    child's child mask, a leaf's :func:`leaf_blocks`) and ``q`` the child's index in
    the new layout: an interior node is its child pointers alone (its mask word is
    dropped: about a sixth of the words), ``q`` the index of its first pointer; a
    leaf keeps its two words, ``q`` the first. The root keeps its mask at word 0, its
    pointers from word 1 (its index). Order is kept: the kernels see the same nodes
    at the same relative places.

    Expects a payload of fewer than ``2^24`` words (``ValueError`` otherwise: no room
    for ``m``); nodes are found from the root down (every node below the root is some
    pointer's target), checked by :func:`pointer_levels`.
    """
    return packed_layout(words, depth, list(pointer_levels(words, depth)))[0]


def packed_layout(
    words: NDArray[np.uint32],
    depth: int,
    levels: list[tuple[int, NDArray[np.int64], NDArray[np.int64]]],
) -> tuple[NDArray[np.uint32], NDArray[np.int64]]:
    """:func:`pack_words` of a payload whose :func:`pointer_levels` are ``levels``, and the
    new index of every word of the payload ((W,) int64; that of a dropped word unused)."""
    if words.shape[0] >= PACKED_WORDS:
        raise ValueError(f"{words.shape[0]} words: packed pointers need fewer than 2^24")
    keep = np.ones(words.shape[0], dtype=bool)
    for level, _, ptrs in levels:
        if level + 1 < depth - LEAF_DEPTH:
            keep[ptrs] = False  # the mask words of the interior nodes below the root
    index = np.cumsum(keep) - 1  # of each kept word in the new layout
    out = words.astype(np.uint32, copy=True)
    for level, slots, ptrs in levels:
        if level + 1 < depth - LEAF_DEPTH:
            child_masks = words[ptrs] & np.uint32(0xFF)
            targets = index[ptrs + 1]  # the child's first pointer
        else:
            child_masks = leaf_blocks(words[ptrs], words[ptrs + 1])
            targets = index[ptrs]
        out[slots] = targets.astype(np.uint32) | (child_masks << np.uint32(PACKED_INDEX_BITS))
    return out[keep], index


def sibling_prefixes(
    words: NDArray[np.uint32], depth: int, levels: PointerLevels
) -> tuple[list[NDArray[np.uint64]], list[int], int]:
    """The depth-first order's sibling prefixes of a payload's child pointers
    (:func:`svdag.voxel_order.sibling_prefix`, found from the payload's words).

    Args:
        words: the payload (docs/format.md).
        depth: its depth.
        levels: its :func:`pointer_levels`.

    Returns:
        ``(prefixes, widest, total)``: per interior level, root first, the (len(slots),)
        uint64 prefix of each pointer of ``levels`` (the voxels of its node's children
        before it); per level its largest node's voxel count; the DAG's voxel count.

    Raises:
        ValueError: the DAG has ``2^63`` voxels or more.
    """
    if not levels:  # the root is a leaf, or the grid is empty
        root = words[:2] if depth == LEAF_DEPTH and words.size >= 2 else np.zeros(2, np.uint32)
        return [], [], int(popcount64(_leaf_masks(root, np.zeros(1, np.int64)))[0])
    prefixes: list[NDArray[np.uint64]] = []
    widest: list[int] = []
    counts: NDArray[np.uint64] | None = None  # the voxels of each node of the level below
    for level, slots, ptrs in reversed(levels):
        if level + 1 == depth - LEAF_DEPTH:  # pointers to leaves
            sizes = popcount64(_leaf_masks(words, ptrs)).astype(np.uint64)
        elif counts is None:  # (nodes without children below: a hostile payload's)
            sizes = np.zeros(ptrs.size, dtype=np.uint64)
        else:
            sizes = counts[np.searchsorted(np.unique(ptrs), ptrs)]
        if float(sizes.sum(dtype=np.float64)) >= _MAX_VOXELS:
            raise ValueError(f"level {level}: 2^63 voxels or more, too many to colour")
        starts = np.unique(levels[level - 1][2]) if level else np.zeros(1, dtype=np.int64)
        prefix, counts = _level_prefixes(starts, slots, sizes)
        prefixes.append(prefix)
        widest.append(int(counts.max()) if counts.size else 0)
    prefixes.reverse()
    widest.reverse()
    return prefixes, widest, 0 if counts is None else int(counts.sum())


def _leaf_masks(words: NDArray[np.uint32], at: NDArray[np.int64]) -> NDArray[np.uint64]:
    """(len(at),) uint64: the leaves at word indices ``at`` (``words[a] | words[a + 1] << 32``)."""
    lo = words[at].astype(np.uint64)
    masks: NDArray[np.uint64] = lo | (words[at + 1].astype(np.uint64) << np.uint64(32))
    return masks


def _level_prefixes(
    starts: NDArray[np.int64], slots: NDArray[np.int64], sizes: NDArray[np.uint64]
) -> tuple[NDArray[np.uint64], NDArray[np.uint64]]:
    """Sibling prefixes of one level's pointers, and its nodes' voxel counts.

    Args:
        starts: (n,) the level's nodes (word indices, increasing).
        slots: (p,) its pointers' word indices, node by node, increasing.
        sizes: (p,) the voxels of the child each pointer points to.
    """
    owner = np.searchsorted(starts, slots, side="right") - 1
    inclusive = np.cumsum(sizes, dtype=np.uint64)
    exclusive = inclusive - sizes
    first = np.searchsorted(owner, np.arange(starts.size), side="left")
    end = np.searchsorted(owner, np.arange(starts.size), side="right")
    prefix: NDArray[np.uint64] = exclusive - exclusive[first[owner]]
    has = end > first  # (a node of no children: a hostile payload's)
    last = np.maximum(end - 1, 0)
    first_c = np.minimum(first, max(slots.size - 1, 0))
    counts: NDArray[np.uint64] = np.where(
        has, inclusive[last] - exclusive[first_c], np.uint64(0)
    ).astype(np.uint64)
    return prefix, counts


def device_prefixes(
    dev: Any,
    words: NDArray[np.uint32],
    depth: int,
    levels: PointerLevels,
    index: NDArray[np.int64] | None,
    device_words: NDArray[np.uint32],
) -> tuple[Any, Any, int, int]:
    """The sibling prefixes of a payload on the device, in the device words' indexing.

    Args:
        dev: the :class:`svdag_opencl.device.Device`.
        words, depth, levels: the payload and its :func:`pointer_levels`.
        index: the device index of every payload word (the packed layout's, from
            :func:`packed_layout`), ``None`` for the payload as it is.
        device_words: the words as uploaded (packed, or ``words``).

    Returns:
        ``(prefixes, prefix64, wide_levels, voxels)``: the buffers and the count of
        :class:`DeviceColors`, and the DAG's voxel count.
    """
    prefixes, widest, total = sibling_prefixes(words, depth, levels)
    wide = max((i + 1 for i, w in enumerate(widest) if w >= WIDE_COUNT), default=0)
    slots = [lv[1] if index is None else index[lv[1]] for lv in levels]
    p64 = np.zeros(max((int(a.max()) + 1 for a in slots[:wide] if a.size), default=1), np.uint64)
    for at, prefix in zip(slots[:wide], prefixes[:wide], strict=True):
        p64[at] = prefix
    top = 0 if wide else min(TOP_LEVELS, len(levels))
    table = top_table(device_words, depth, slots, prefixes, top, packed=index is not None)
    narrow = level_prefixes(slots, prefixes, wide, table, top)
    mf = cl.mem_flags
    b64 = cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=p64)
    return _device_words(dev, narrow), b64, wide, total


def top_table(
    device_words: NDArray[np.uint32],
    depth: int,
    slots: list[NDArray[np.int64]],
    prefixes: list[NDArray[np.uint64]],
    top: int,
    *,
    packed: bool,
) -> NDArray[np.uint32]:
    """The lane index walk's table of the top ``top`` levels (colors_simd.h): for each
    cell of level ``top`` (``8^top`` of them, child indices from the root down, the
    root's the most significant), the node that holds it (what the walk would hold
    there: the pointer word to it, packed; its word index, unpacked) and the voxels
    before it in the depth-first order (below 2^32); 0, 0 for an empty cell.

    Returns:
        (2 * 8^top,) uint32, node and count of cell ``i`` at ``2 i`` and ``2 i + 1``.
    """
    table = np.zeros(2 << (3 * top), dtype=np.uint32)
    if top == 0:
        return table
    cells = np.zeros(1, dtype=np.int64)
    node = np.full(1, 1 if packed else 0, dtype=np.int64)  # (the root: dag.h's root_node)
    mask = device_words[:1].astype(np.int64) & 0xFF
    base = np.zeros(1, dtype=np.uint64)
    entry = np.zeros(1, dtype=np.uint32)
    for level in range(top):
        owner, child = np.nonzero((mask[:, None] >> np.arange(8)) & 1)
        rank = popcount8((mask[owner] & ((1 << child) - 1)).astype(np.uint8)).astype(np.int64)
        slot = node[owner] + (0 if packed else 1) + rank
        entry = device_words[slot]
        base = base[owner] + prefixes[level][np.searchsorted(slots[level], slot)]
        cells = cells[owner] << 3 | child
        if packed:
            node, mask = (entry & 0xFFFFFF).astype(np.int64), (entry >> 24).astype(np.int64)
        else:
            node = entry.astype(np.int64)
            mask = device_words[node].astype(np.int64) & 0xFF  # (a leaf's: unused)
    table[2 * cells] = entry
    table[2 * cells + 1] = base.astype(np.uint32)
    return table


def level_prefixes(
    slots: list[NDArray[np.int64]],
    prefixes: list[NDArray[np.uint64]],
    wide: int,
    table: NDArray[np.uint32],
    top: int,
) -> NDArray[np.uint32]:
    """The ``prefixes`` buffer of colors.h: a header of two words per level (its first
    slot; its data's first word | log2(bytes a prefix) << 30) and two more (the first
    word of the :func:`top_table`, its levels), then each level's prefixes from level
    ``wide`` on, indexed by slot minus the level's first, in the narrowest of 1, 2 or 4
    bytes that holds them, then the table.

    Args:
        slots: per interior level, its pointers' device word indices (increasing).
        prefixes: per level, their sibling prefixes (below 2^32 from level ``wide`` on).
        wide: the levels (from the root) left to ``prefix64``.
        table, top: the :func:`top_table` and its levels.
    """
    header = np.zeros(2 * PREFIX_LEVELS + 2, dtype=np.uint32)
    parts: list[bytes] = []
    at = header.size  # words
    for level in range(wide, len(slots)):
        prefix, where = prefixes[level], slots[level]
        if not where.size:
            continue
        first = int(where.min())
        largest = int(prefix.max())
        width_log2 = 0 if largest < 1 << 8 else 1 if largest < 1 << 16 else 2
        data = np.zeros(int(where.max()) - first + 1, dtype=f"<u{1 << width_log2}")
        data[where - first] = prefix
        raw = data.tobytes()
        raw += bytes(-len(raw) % 4)
        header[2 * level : 2 * level + 2] = (first, at | width_log2 << 30)
        parts.append(raw)
        at += len(raw) // 4
    header[2 * PREFIX_LEVELS : 2 * PREFIX_LEVELS + 2] = (at, top)
    if at + table.size >= 1 << 30:
        raise ValueError(f"{at + table.size} words of prefixes: more than 2^30")
    raw = header.astype("<u4").tobytes() + b"".join(parts) + table.astype("<u4").tobytes()
    out: NDArray[np.uint32] = np.frombuffer(raw + bytes(4), dtype="<u4").astype(np.uint32)
    return out


def device_stream(dev: Any, stream: bytes, parsed: ColorStream | None = None) -> Any:
    """A colour stream on the device: its bytes as little-endian uint32 words (the last
    one zero-padded), two zero words, and its :func:`block_table` (a narrow stream's:
    :func:`is_narrow`) or its :func:`group_table`.

    Args:
        dev: the :class:`svdag_opencl.device.Device`.
        stream: the SVCC stream.
        parsed: ``ColorStream.parse(stream)``, when the caller has it.

    Raises:
        FormatError: the stream is not a valid SVCC stream.
    """
    return _device_words(dev, stream_words(stream, parsed))


def stream_words(stream: bytes, parsed: ColorStream | None = None) -> NDArray[np.uint32]:
    """The words of :func:`device_stream` on the host."""
    checked = ColorStream.parse(stream) if parsed is None else parsed
    at = -(-len(stream) // 4) + 2  # the table's first word
    narrow = is_narrow(checked, stream)
    table = block_table(checked, stream, at) if narrow else group_table(checked)
    padded = bytes(stream) + bytes(8 + -len(stream) % 4) + table.astype("<u4").tobytes()
    padded += bytes(-len(padded) % 4)
    return np.frombuffer(padded, dtype="<u4").astype(np.uint32)


def _weight_bits(stream: ColorStream, data: bytes) -> tuple[int, int]:
    """The bit of a stream's weight section and the bit after its last weight (colors.h's
    ``Svcc.weights_bit`` and ``end``)."""
    chunks = -(-stream.count // (1 << stream.chunk_log2))
    records_byte = 32 + 8 * (2 * chunks + 1)
    weights_bit = 8 * (records_byte + -(-stream.blocks * record_bits(stream.chunk_log2) // 8))
    return weights_bit, weights_bit + int.from_bytes(bytes(data[24:32]), "little")


def is_narrow(stream: ColorStream, data: bytes) -> bool:
    """Whether the kernels read a stream (``data``, parsed: ``stream``) with uint indices and
    bits, from its :func:`block_table` (colors.h's ``Svcc.narrow``): fewer than ``2^32``
    voxels and ``2^32 - 64`` bits."""
    return stream.count < 1 << 32 and _weight_bits(stream, data)[1] < (1 << 32) - 64


def block_table(stream: ColorStream, data: bytes, at: int) -> NDArray[np.uint32]:
    """The block table of a narrow stream (colors.h), for word ``at`` of the device words:
    per group of ``2^GROUP_LOG2`` voxels (and one more) the block holding its first voxel
    (``min(g 2^GROUP_LOG2, n - 1)``), zero words up to a multiple of 4 (from word 0),
    then a record of 4 words per block and a zero one: its first voxel, the device bit of
    its first weight, ``e0 | bits << 24`` (bits a weight; 24 for raw), ``e1``.

    Memory: 16 bytes a block (its record in the stream takes ``2k + 57`` bits, 81 at
    ``k = 12``), 4 bytes per ``2^GROUP_LOG2`` voxels, 32 bytes more at most.

    Returns:
        (groups + 1 + padding + 4 (m + 1),) uint32.
    """
    weights_bit, _ = _weight_bits(stream, data)
    n, m = stream.count, stream.blocks
    groups = -(-n // (1 << GROUP_LOG2))
    first = np.minimum(np.arange(groups + 1, dtype=np.int64) << GROUP_LOG2, max(n - 1, 0))
    block = np.maximum(np.searchsorted(stream.starts, first, side="right") - 1, 0)
    bits = np.where(stream.modes == RAW_MODE, RAW_BITS, stream.modes).astype(np.uint64)
    e = stream.endpoints.astype(np.uint64)
    rgb = e[:, :, 0] | e[:, :, 1] << np.uint64(8) | e[:, :, 2] << np.uint64(16)  # (m, 2)
    records = np.zeros((m + 1, 4), dtype=np.uint32)
    records[:m, 0] = stream.starts
    records[:m, 1] = weights_bit + stream.weight_offsets
    records[:m, 2] = rgb[:, 0] | bits << np.uint64(24)
    records[:m, 3] = rgb[:, 1]
    pad = np.zeros(-(at + groups + 1) % 4, dtype=np.uint32)
    return np.concatenate([block.astype(np.uint32), pad, records.reshape(-1)])


def group_table(stream: ColorStream) -> NDArray[np.uint32]:
    """The decoders' group table of a wide colour stream (colors.h): for each group of
    ``2^H`` voxels, ``H = min(k, GROUP_LOG2)``, ``lo | hi << 16``: its voxels lie in the
    blocks ``lo .. hi - 1`` counted from the first block of its chunk.

    Returns:
        (ceil(n / 2^H),) little-endian uint32 (a chunk has at most 4096 blocks).
    """
    k = stream.chunk_log2
    shift = min(k, GROUP_LOG2)
    first_voxel = np.arange(0, stream.count, 1 << shift, dtype=np.int64)
    last_voxel = np.minimum(first_voxel + (1 << shift), stream.count) - 1
    lo = np.searchsorted(stream.starts, first_voxel, side="right") - 1
    hi = np.searchsorted(stream.starts, last_voxel, side="right")
    chunk_first = np.searchsorted(stream.starts, (first_voxel >> k) << k, side="left")
    return ((lo - chunk_first) | (hi - chunk_first) << 16).astype("<u4")


def device_colors(
    dev: Any,
    stream: bytes,
    words: NDArray[np.uint32],
    depth: int,
    levels: PointerLevels,
    index: NDArray[np.int64] | None,
    device_words: NDArray[np.uint32],
) -> DeviceColors:
    """The colour data of a DAG on the device (see :class:`DeviceColors`; arguments as
    :func:`device_prefixes`, and the SVCC stream of the DAG's colours).

    Raises:
        FormatError: the stream is not a valid SVCC stream.
        ValueError: it does not hold one colour per set voxel of the DAG.
    """
    checked = ColorStream.parse(stream)
    p32, p64, wide, total = device_prefixes(dev, words, depth, levels, index, device_words)
    return stream_colors(dev, stream, checked, (p32, p64, wide), total)


def stream_colors(
    dev: Any, stream: bytes, checked: ColorStream, walk: tuple[Any, Any, int], voxels: int
) -> DeviceColors:
    """The :class:`DeviceColors` of a checked stream and the index walk's buffers.

    Args:
        dev: the :class:`svdag_opencl.device.Device`.
        stream, checked: the SVCC stream and ``ColorStream.parse(stream)``.
        walk: ``(prefixes, prefix64, wide_levels)`` on the device (the plain layout's
            :func:`device_prefixes`, or an SSVDAG's counts).
        voxels: the DAG's voxel count.

    Raises:
        ValueError: the stream does not hold one colour per set voxel.
    """
    if checked.count != voxels:
        raise ValueError(
            f"the colour stream holds {checked.count} colours; the DAG has {voxels} voxels"
        )
    host = stream_words(stream, checked)
    return DeviceColors(
        prefixes=walk[0],
        prefix64=walk[1],
        wide_levels=walk[2],
        stream=_device_words(dev, host),
        count=checked.count,
        max_error=checked.max_error,
        table_bytes=int(host.nbytes) - 4 * (-(-len(stream) // 4) + 2),
    )


def load_dag(
    source: DagSource | DeviceDag,
    *,
    packed: bool = True,
    trusted: bool = False,
    colors: bytes | None = None,
) -> DeviceDag:
    """The DAG of a ``.svdag`` file on the device, uploading its payload unless cached.

    Args:
        source: the file's bytes (checked, CRC included), a decoded :class:`SvdagFile`,
            or a :class:`DeviceDag` (returned as it is).
        packed: upload the packed layout (:func:`pack_words`) where the payload allows;
            ``False`` uploads the payload as it is (the ``-DTRACE_UNPACKED`` kernels,
            which larger payloads always use).
        trusted: the payload was written by this project's builder (a build's own
            result, a DAG from the store), so an unpacked one goes up without the
            pointer walk of :func:`pointer_levels` (which costs minutes and gigabytes
            on a depth-17 payload). The packed layout, and colours, walk the pointers
            anyway.
        colors: the SVCC stream of the DAG's colours (:mod:`svdag.colors`) for a file
            that does not carry it (version 1); by default the file's own
            (``SvdagFile.colors``, version 2). With a stream, :attr:`DeviceDag.colors`
            is uploaded too.

    Raises:
        ValueError: the depth is beyond the tracer, (untrusted) a pointer or mask
            would take the kernels outside the payload, or the colours do not fit the
            DAG (one per set voxel); ``colors`` given with a :class:`DeviceDag`.
        FormatError: the colour stream is not valid.
    """
    if isinstance(source, DeviceDag):
        if colors is not None:
            raise ValueError("colours are uploaded with the DAG, not added to a DeviceDag")
        return source
    if isinstance(source, SvdagFile):
        f = source
        crc: int | None = None
    else:
        f = decode(source)  # verifies the payload CRC-32 against the header
        crc = int(f.header["payload_crc32"])
    if is_ssvdag(f.header):
        from svdag_service.tracer.ssvdag_layout import load_ssvdag  # (builds on this module)

        return load_ssvdag(f, crc, colors=colors)
    require_plain(f.header)  # the kernels of trace.cl read the plain layout only
    stream = colors if colors is not None else f.colors
    grid = Grid.from_header(f.header)
    if grid.depth > MAX_DEPTH:
        raise ValueError(f"depth {grid.depth} is above the tracer's limit of {MAX_DEPTH}")
    dev = get_context()
    words = np.ascontiguousarray(f.words, dtype=np.uint32)
    packed = packed and words.shape[0] < PACKED_WORDS
    key = (id(dev.context), int(packed), *_payload_key(words, grid.depth, crc))
    key = (*key, *stream_key(stream))
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None:
            _cache.move_to_end(key)
        else:
            entry = _upload(dev, words, grid.depth, packed=packed, trusted=trusted, stream=stream)
            _cache[key] = entry
            _evict()
    return DeviceDag(
        grid=grid,
        words=entry.words,
        payload_words=int(words.shape[0]),
        voxels=int(f.header["voxels"]),
        box=entry.box,
        packed=packed,
        colors=entry.colors,
    )


def _upload(
    dev: Any,
    words: NDArray[np.uint32],
    depth: int,
    *,
    packed: bool,
    trusted: bool,
    stream: bytes | None,
) -> _Entry:
    """A payload's device words (packed or as it is), its box and its colour data."""
    host = words if words.size else np.zeros(2, dtype=np.uint32)
    walk = packed or stream is not None or not trusted
    levels = list(pointer_levels(host, depth)) if walk else []  # (checks the pointers)
    index: NDArray[np.int64] | None = None
    if packed:
        device_host, index = packed_layout(host, depth, levels)
    else:
        device_host = host
    colors = None
    if stream is not None:
        colors = device_colors(dev, stream, host, depth, levels, index, device_host)
    return _Entry(_device_words(dev, device_host), occupied_box(words, depth), colors)


def cached_upload(
    layout_id: int,
    words: NDArray[np.uint32],
    depth: int,
    crc: int | None,
    upload: Callable[[], tuple[Any, Box, DeviceColors | None]],
    stream: bytes | None = None,
) -> tuple[Any, Box, DeviceColors | None]:
    """The device words, box and colour data of a payload in another layout
    (``layout_id``, above 1: 0 and 1 are this module's unpacked and packed), from the
    cache or ``upload()``.

    Args:
        stream: the colour stream ``upload`` puts on the device (part of the key), if any.

    Returns:
        ``(buffer, box, colors)``, as cached under the payload's content, the stream's
        and ``layout_id``.
    """
    key = (id(get_context().context), layout_id, *_payload_key(words, depth, crc))
    key = (*key, *stream_key(stream))
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None:
            _cache.move_to_end(key)
        else:
            entry = _Entry(*upload())
            _cache[key] = entry
            _evict()
    return entry.words, entry.box, entry.colors


def stream_key(stream: bytes | None) -> tuple[int, ...]:
    """The part of a cache key that names a colour stream (none without one)."""
    if stream is None:
        return ()
    return len(stream), zlib.crc32(stream), zlib.adler32(stream)


def _device_words(dev: Any, host: NDArray[np.uint32]) -> Any:
    """A read-only device buffer holding ``host``.

    On a CPU device the buffer is host memory of our own, in 2 MB pages where Linux
    grants them (``MADV_HUGEPAGE``): the traversal's scattered reads then miss the TLB
    far less (about 8 % more random rays a second on a 20 MB DAG). The buffer keeps
    that memory alive (pyopencl holds the host array of a ``USE_HOST_PTR`` buffer).
    """
    mf = cl.mem_flags
    if not dev.device.type & cl.device_type.CPU or not hasattr(mmap, "MADV_HUGEPAGE"):
        return cl.Buffer(dev.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
    area = mmap.mmap(-1, host.nbytes + HUGE_PAGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    area.madvise(mmap.MADV_HUGEPAGE)
    start = -np.frombuffer(area, dtype=np.uint8, count=1).ctypes.data % HUGE_PAGE
    words = np.frombuffer(area, dtype=np.uint32, count=host.size, offset=start)
    words[:] = host
    return cl.Buffer(dev.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=words)


device_buffer = _device_words  # (for the other layouts' uploads)


def _evict() -> None:
    """Drop the least recently used payloads beyond the cache's limits (lock held)."""
    total = sum(e.nbytes for e in _cache.values())
    while len(_cache) > 1 and (len(_cache) > CACHE_ENTRIES or total > CACHE_BYTES):
        _, old = _cache.popitem(last=False)
        total -= old.nbytes


def clear_cache() -> None:
    """Forget every payload uploaded by :func:`load_dag`."""
    with _cache_lock:
        _cache.clear()


def cached_payloads() -> int:
    """How many payloads the device cache holds."""
    with _cache_lock:
        return len(_cache)


def cached_bytes() -> int:
    """The device bytes of the cache's entries (words and colour data)."""
    with _cache_lock:
        return sum(e.nbytes for e in _cache.values())
