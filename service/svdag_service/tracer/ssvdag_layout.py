"""The device layout of an SSVDAG file (docs/format.md, "The ssvdag encoding") for
``trace_ssvdag.cl``.

The payload goes to the device as it is (``opencl/svdag_opencl/ssvdag.h``), after a
small table: ``TRACE_MAX_DEPTH`` level bases (where each level starts, in halfwords
for an interior level, in words for the leaf level), the root's mirror and name, the
place of the child headers, then per interior level a short table of ``2^13`` names,
the first ``min(8192, nodes)`` nodes of the level in node order (what a short pointer
names). After the payload, the child headers (:func:`child_headers`): for each
pointer its child's mask, so that a descent need not wait for the child's own words.
Names are indices into the device words: table, payload and child headers are one
buffer. With colours, the index walk's data beside them (:func:`device_counts`):
each pointer's child's voxel count. Everything the kernels rely on to stay inside the
payload is checked first by :func:`svdag.ssvdag.read_symmetric` (pointers in range,
nodes tiling their levels, masks and long flags), which also gives the symmetric DAG
whose box of set voxels (:func:`symmetric_box`) the kernels trace within.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import LEAF_DEPTH, SSVDAG_TABLE_AT, TRACE_MAX_DEPTH
from svdag_opencl.device import get_context

from svdag.colors import ColorStream
from svdag.format import SvdagFile
from svdag.grid import Grid
from svdag.nodes import popcount8, popcount64
from svdag.ssvdag import SHORT_BITS, SHORT_NODES, read_symmetric, short_starts
from svdag.symmetric import SymmetricDag, SymmetricLevel, mirror_leaves, mirror_masks
from svdag_service.tracer.layout import (
    COLOR_OPTIONS,
    HALVES,
    LEAF_PLANES,
    WIDE_COUNT,
    Box,
    DeviceColors,
    DeviceDag,
    cached_upload,
    device_buffer,
    leaf_blocks,
    level_prefixes,
    stream_colors,
)

PROGRAM = "trace_ssvdag"
"""The OpenCL program (``opencl/svdag_opencl/trace_ssvdag.cl``) that traces these words."""
ROOT_MIRROR_AT = TRACE_MAX_DEPTH  # ssvdag.h's SSVDAG_ROOT_MIRROR
ROOT_AT = TRACE_MAX_DEPTH + 1  # ssvdag.h's SSVDAG_ROOT
MASKS_AT = TRACE_MAX_DEPTH + 2  # ssvdag.h's SSVDAG_MASKS
LAYOUT_ID = 2  # this layout's in layout.py's device cache
TAIL_WORDS = 2  # zeros after the payload: the SIMD tracer reads words in pairs
MAX_NAME = 1 << 31  # names (halfword indices) stay below this: the SIMD lanes are int
_MAX_VOXELS = 2.0**63  # (uint64 sums of counts stay exact below this)


@dataclass(frozen=True)
class SsvdagDeviceDag(DeviceDag):
    """A :class:`~svdag_service.tracer.layout.DeviceDag` whose words are an SSVDAG's
    device layout (traced by :data:`PROGRAM`; with colours, :attr:`colors` holds the
    counts of :func:`device_counts` and the stream)."""

    program: str = PROGRAM

    @property
    def build_options(self) -> tuple[str, ...]:
        return ()

    def color_options(self) -> tuple[str, ...]:
        """Build options of the SSVDAG tracers that also return colours.

        Raises:
            ValueError: the DAG has no colours.
        """
        if self.colors is None:
            raise ValueError("this DAG has no colours")
        return COLOR_OPTIONS


def table_words(depth: int) -> int:
    """Words of the table before the payload: the header and ``2^13`` names for each
    interior level (level 0's unused) of a DAG of ``depth``."""
    return SSVDAG_TABLE_AT + (max(depth - LEAF_DEPTH, 0) << SHORT_BITS)


def level_bases(f: SvdagFile, table: int) -> NDArray[np.int64]:
    """(D - 1,) the device name of each level's start: ``2 (table + offset)`` (a
    halfword) for an interior level, ``table + offset`` (a word) for the leaf level."""
    offsets = np.array([info.offset for info in f.levels], dtype=np.int64) + table
    bases = 2 * offsets
    bases[-1] = offsets[-1]
    return bases


def fill_table(out: NDArray[np.uint32], f: SvdagFile, sym: SymmetricDag, table: int) -> None:
    """The table's words (of a checked file and its symmetric DAG) into ``out``: level
    bases, root mirror and name, and each interior level's short table (the device
    names of its first ``min(8192, nodes)`` nodes)."""
    bases = level_bases(f, table)
    out[: bases.shape[0]] = bases
    out[ROOT_MIRROR_AT] = sym.root_transform
    out[ROOT_AT] = bases[0]
    for level in range(1, f.depth - LEAF_DEPTH):
        names = bases[level] + short_starts(f, level)
        at = SSVDAG_TABLE_AT + (level << SHORT_BITS)
        out[at : at + names.shape[0]] = names


def pointer_starts(lvl: SymmetricLevel) -> NDArray[np.int64]:
    """The halfword, in its level, where each node of an interior level starts."""
    sizes = (
        1
        + popcount8(lvl.masks).astype(np.int64)
        + np.bincount(
            np.repeat(np.arange(lvl.nodes), popcount8(lvl.masks).astype(np.int64)),
            weights=lvl.children >= SHORT_NODES,
            minlength=lvl.nodes,
        ).astype(np.int64)
    )
    starts: NDArray[np.int64] = np.cumsum(sizes) - sizes
    return starts


def pointer_halfwords(lvl: SymmetricLevel) -> NDArray[np.int64]:
    """The halfword, in its level, of each pointer of an interior level in file order
    (node-major, child order): each node is its header, then a halfword per short
    pointer and two per long one (long exactly when the child's number is 8192 or more)."""
    counts = popcount8(lvl.masks).astype(np.int64)
    k = int(lvl.children.shape[0])
    owner = np.repeat(np.arange(lvl.nodes), counts)
    items = owner + np.arange(k) + 1  # (headers before a pointer: its node's and those above)
    sizes = np.ones(lvl.nodes + k, dtype=np.int64)
    sizes[items] = 1 + (lvl.children >= SHORT_NODES)
    starts = np.cumsum(sizes) - sizes
    at: NDArray[np.int64] = starts[items]
    return at


def child_headers(f: SvdagFile, sym: SymmetricDag) -> NDArray[np.uint16]:
    """The child headers (ssvdag.h): per halfword of the payload's interior levels, for
    a pointer's first halfword the stored mask of its child (an interior node's
    header, a leaf's block mask); 0 elsewhere."""
    out = np.zeros(2 * f.levels[-1].offset, dtype=np.uint16)
    halves = np.ascontiguousarray(f.words, dtype="<u4").view("<u2")
    for level, lvl in enumerate(sym.interior):
        if level + 1 < len(sym.interior):
            below = f.levels[level + 1].offset * 2 + pointer_starts(sym.interior[level + 1])
            child_masks = halves[below][lvl.children]
        else:
            leaves = sym.leaves[lvl.children]
            lo = (leaves & np.uint64(0xFFFFFFFF)).astype(np.uint32)
            child_masks = leaf_blocks(lo, (leaves >> np.uint64(32)).astype(np.uint32))
        out[2 * f.levels[level].offset + pointer_halfwords(lvl)] = child_masks
    return out


def device_words(f: SvdagFile, sym: SymmetricDag) -> NDArray[np.uint32]:
    """The device words of a checked SSVDAG file (its symmetric DAG ``sym``, in file
    order): the table, the payload, two zeros, the child headers.

    Raises:
        ValueError: the words would hold names of ``2^31`` or more.
    """
    table = table_words(f.depth)
    masks = child_headers(f, sym)
    first = table + int(f.words.shape[0]) + TAIL_WORDS  # (the child headers' first word)
    total = first + -(-masks.shape[0] // 2) + 1
    if 4 * total >= MAX_NAME:
        raise ValueError(f"{total} device words: the SSVDAG tracer needs fewer than 2^29")
    out = np.zeros(total, dtype=np.uint32)
    out.view("<u2")[2 * first : 2 * first + masks.shape[0]] = masks
    out[MASKS_AT] = 2 * first - 2 * table  # (the payload's first halfword is name 2 table)
    fill_table(out, f, sym, table)
    out[table : first - TAIL_WORDS] = f.words
    return out


def pointer_counts(
    f: SvdagFile, sym: SymmetricDag, table: int
) -> tuple[list[NDArray[np.int64]], list[NDArray[np.uint64]], int]:
    """What the index walk (ssvdag_colors.h) adds up, of a checked file and its symmetric
    DAG ``sym`` (file order).

    Returns:
        ``(names, counts, voxels)``: per interior level, root first, the device names of
        its pointers' first halfwords (increasing) and the (same length) voxel count of
        each pointer's child, a stored node's count (a mirror moves its voxels, not their
        number); and the DAG's voxel count.

    Raises:
        ValueError: the DAG holds ``2^63`` voxels or more.
    """
    bases = level_bases(f, table)
    below = popcount64(sym.leaves).astype(np.uint64)  # the voxels of each node a level down
    names: list[NDArray[np.int64]] = []
    counts: list[NDArray[np.uint64]] = []
    for level in reversed(range(len(sym.interior))):
        lvl = sym.interior[level]
        child = below[lvl.children]
        if float(child.sum(dtype=np.float64)) >= _MAX_VOXELS:
            raise ValueError(f"level {level}: 2^63 voxels or more, too many to colour")
        names.append(bases[level] + pointer_halfwords(lvl))
        counts.append(child)
        below = np.zeros(lvl.nodes, dtype=np.uint64)
        if child.size:  # (every node has a child but an empty root)
            below = np.add.reduceat(child, lvl.first_child()[:-1]).astype(np.uint64)
    names.reverse()
    counts.reverse()
    return names, counts, int(below.sum()) if below.size else 0


def device_counts(
    dev: Any, f: SvdagFile, sym: SymmetricDag, table: int
) -> tuple[tuple[Any, Any, int], int]:
    """The index walk's buffers on the device: colors.h's ``prefixes`` layout holding
    :func:`pointer_counts` (each level's in 1, 2 or 4 bytes), indexed by pointer name,
    and ``prefix64`` (a ulong per pointer name) for the top levels with a count of
    ``2^32`` or more.

    Returns:
        ``((prefixes, prefix64, wide_levels), voxels)``.
    """
    names, counts, total = pointer_counts(f, sym, table)
    wide = max(
        (i + 1 for i, c in enumerate(counts) if c.size and int(c.max()) >= WIDE_COUNT), default=0
    )
    p64 = np.zeros(max((int(n.max()) + 1 for n in names[:wide] if n.size), default=1), np.uint64)
    for at, count in zip(names[:wide], counts[:wide], strict=True):
        p64[at] = count
    narrow = level_prefixes(names, counts, wide, np.zeros(2, dtype=np.uint32), 0)
    b64 = cl.Buffer(dev.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=p64)
    return (device_buffer(dev, narrow), b64, wide), total


def symmetric_box(sym: SymmetricDag) -> Box:
    """The smallest box of voxels that holds every set voxel of a symmetric DAG
    (as :func:`svdag_service.tracer.layout.occupied_box` of the plain DAG)."""
    if sym.depth == LEAF_DEPTH:
        has_voxels = bool(sym.leaves.size) and int(sym.leaves[0]) != 0
    else:
        has_voxels = int(sym.interior[0].masks[0]) != 0
    if not has_voxels:
        return (0, 0, 0), (0, 0, 0)
    lo = tuple(_extreme(sym, a, upper=False) for a in range(3))
    hi = tuple(_extreme(sym, a, upper=True) + 1 for a in range(3))
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


def _extreme(sym: SymmetricDag, axis: int, *, upper: bool) -> int:
    """The lowest (``upper``: highest) coordinate along ``axis`` of a set voxel of a
    non-empty symmetric DAG: from the root down, keeping the (node, mirror) pairs that
    hold it; a node seen under mirror ``M`` has world child ``c`` in stored slot ``c ^ M``."""
    nodes = np.zeros(1, dtype=np.int64)
    seen = np.full(1, sym.root_transform, dtype=np.int64)
    coord = 0
    for level, lvl in enumerate(sym.interior):
        world = mirror_masks(lvl.masks[nodes], seen).astype(np.int64)
        near, far = HALVES[axis][int(upper)], HALVES[axis][1 - int(upper)]
        side = near if np.any(world & near) else far
        coord += (1 << (sym.depth - 1 - level)) if side == HALVES[axis][1] else 0
        nodes, seen = _children(lvl.masks, lvl.first_child(), lvl, nodes, seen, world & side)
    return coord + _leaf_extreme(sym.leaves, nodes, seen, axis, upper=upper)


def _children(
    masks: NDArray[np.uint8],
    first: NDArray[np.int64],
    lvl: Any,
    nodes: NDArray[np.int64],
    seen: NDArray[np.int64],
    wanted: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The distinct (child, mirror) pairs of the world children ``wanted`` (a world
    child mask per pair) of the pairs ``(nodes, seen)``."""
    owner, child = np.nonzero((wanted[:, None] >> np.arange(8)) & 1)
    slot = child ^ seen[owner]
    node = nodes[owner]
    below = (masks[node].astype(np.int64) & ((1 << slot) - 1)).astype(np.uint8)
    at = first[node] + popcount8(below).astype(np.int64)
    pairs = np.unique(lvl.children[at].astype(np.int64) * 8 + (seen[owner] ^ lvl.transforms[at]))
    return pairs >> 3, pairs & 7


def _leaf_extreme(
    leaves: NDArray[np.uint64],
    nodes: NDArray[np.int64],
    seen: NDArray[np.int64],
    axis: int,
    *,
    upper: bool,
) -> int:
    """The extreme coordinate along ``axis`` inside the leaves ``nodes`` seen under ``seen``."""
    world = np.zeros(nodes.shape[0], dtype=np.uint64)
    for m in range(8):
        pick = seen == m
        world[pick] = mirror_leaves(leaves[nodes[pick]], m)
    union = int(np.bitwise_or.reduce(world)) if world.size else 0
    for v in (3, 2, 1, 0) if upper else (0, 1, 2, 3):
        if union & LEAF_PLANES[axis][v]:
            return v
    raise AssertionError("a non-empty node with no set voxel")


def load_ssvdag(f: SvdagFile, crc: int | None, *, colors: bytes | None = None) -> SsvdagDeviceDag:
    """The DAG of a decoded SSVDAG file on the device, checked, uploaded unless cached.

    Args:
        f: the decoded file (:func:`svdag.format.decode`: header and crc checked).
        crc: its payload's CRC-32 when known (the cache key), else computed.
        colors: the SVCC stream of the voxels' colours (grid depth-first order) for a
            file without its own; by default the file's (``SvdagFile.colors``).

    Raises:
        FormatError: the payload breaks docs/format.md's ssvdag encoding (the reader's
            checks), or the colour stream is not valid.
        ValueError: the depth or the size is beyond the tracer, or the colours do not fit
            the DAG (one per set voxel).
    """
    grid = Grid.from_header(f.header)
    if grid.depth > TRACE_MAX_DEPTH:
        raise ValueError(f"depth {grid.depth} is above the tracer's limit of {TRACE_MAX_DEPTH}")
    dev = get_context()
    words = np.ascontiguousarray(f.words, dtype=np.uint32)
    stream = colors if colors is not None else f.colors

    def upload() -> tuple[Any, Box, DeviceColors | None]:
        checked = None if stream is None else ColorStream.parse(stream)
        sym = read_symmetric(f, check_minimal=False)  # (the kernels' bounds)
        host = device_words(f, sym)
        on_device = None
        if stream is not None and checked is not None:
            walk, voxels = device_counts(dev, f, sym, table_words(f.depth))
            on_device = stream_colors(dev, stream, checked, walk, voxels)
        return device_buffer(dev, host), symmetric_box(sym), on_device

    buffer, box, on_device = cached_upload(LAYOUT_ID, words, grid.depth, crc, upload, stream)
    return SsvdagDeviceDag(
        grid=grid,
        words=buffer,
        payload_words=int(words.shape[0]),
        voxels=int(f.header["voxels"]),
        box=box,
        colors=on_device,
    )
