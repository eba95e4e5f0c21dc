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
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import LEAF_DEPTH, PACKED_INDEX_BITS, TRACE_MAX_DEPTH
from svdag_opencl.device import get_context

from svdag.format import SvdagFile, decode
from svdag.grid import Grid

MAX_DEPTH = TRACE_MAX_DEPTH  # integer plane coordinates stay exact in float32 (2^24)
CACHE_ENTRIES = 8
CACHE_BYTES = 2 << 30
HUGE_PAGE = 1 << 21  # bytes: the alignment of the DAG's device words on CPU devices
PACKED_WORDS = 1 << PACKED_INDEX_BITS  # packed pointers hold word indices below this
UNPACKED_OPTIONS = ("-DTRACE_UNPACKED",)
_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)
# Child masks of the lower and the upper half of a node along each axis (child
# index bit a set: the upper half along a).
_HALVES = tuple(
    tuple(sum(1 << c for c in range(8) if (c >> a) & 1 == upper) for upper in (0, 1))
    for a in range(3)
)
# Leaf mask bits (x + 4 y + 16 z) of the voxels at coordinate v (0..3) along each axis.
_LEAF_PLANES = tuple(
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
    """

    grid: Grid
    words: Any  # pyopencl.Buffer
    payload_words: int
    voxels: int
    box: Box
    packed: bool = True

    @property
    def depth(self) -> int:
        return self.grid.depth

    @property
    def build_options(self) -> tuple[str, ...]:
        """OpenCL build options of ``opencl/svdag_opencl/trace.cl`` for this layout."""
        return () if self.packed else UNPACKED_OPTIONS


_cache: OrderedDict[tuple[int, ...], tuple[Any, Box]] = OrderedDict()  # (buffer, box)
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
        near, far = _HALVES[axis][int(upper)], _HALVES[axis][1 - int(upper)]
        side = near if np.any(masks & near) else far
        if side == _HALVES[axis][1]:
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
        if np.any(leaves & np.uint64(_LEAF_PLANES[axis][v])):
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
    if words.shape[0] >= PACKED_WORDS:
        raise ValueError(f"{words.shape[0]} words: packed pointers need fewer than 2^24")
    levels = list(pointer_levels(words, depth))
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
    return out[keep]


def load_dag(
    source: DagSource | DeviceDag, *, packed: bool = True, trusted: bool = False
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
            on a depth-17 payload). The packed layout walks the pointers anyway.

    Raises:
        ValueError: the depth is beyond the tracer, or (untrusted) a pointer or mask
            would take the kernels outside the payload.
    """
    if isinstance(source, DeviceDag):
        return source
    if isinstance(source, SvdagFile):
        f = source
        crc: int | None = None
    else:
        f = decode(source)  # verifies the payload CRC-32 against the header
        crc = int(f.header["payload_crc32"])
    grid = Grid.from_header(f.header)
    if grid.depth > MAX_DEPTH:
        raise ValueError(f"depth {grid.depth} is above the tracer's limit of {MAX_DEPTH}")
    dev = get_context()
    words = np.ascontiguousarray(f.words, dtype=np.uint32)
    packed = packed and words.shape[0] < PACKED_WORDS
    key = (id(dev.context), int(packed), *_payload_key(words, grid.depth, crc))
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None:
            _cache.move_to_end(key)
            buf, box = entry
        else:
            host = words if words.size else np.zeros(2, dtype=np.uint32)
            if packed:
                host = pack_words(host, grid.depth)
            elif not trusted:
                for _ in pointer_levels(host, grid.depth):  # checks the pointers
                    pass
            buf = _device_words(dev, host)
            box = occupied_box(words, grid.depth)
            _cache[key] = (buf, box)
            _evict()
    return DeviceDag(
        grid=grid,
        words=buf,
        payload_words=int(words.shape[0]),
        voxels=int(f.header["voxels"]),
        box=box,
        packed=packed,
    )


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


def _evict() -> None:
    """Drop the least recently used payloads beyond the cache's limits (lock held)."""
    total = sum(int(b.size) for b, _ in _cache.values())
    while len(_cache) > 1 and (len(_cache) > CACHE_ENTRIES or total > CACHE_BYTES):
        _, (old, _) = _cache.popitem(last=False)
        total -= int(old.size)


def clear_cache() -> None:
    """Forget every payload uploaded by :func:`load_dag`."""
    with _cache_lock:
        _cache.clear()


def cached_payloads() -> int:
    """How many payloads the device cache holds."""
    with _cache_lock:
        return len(_cache)
