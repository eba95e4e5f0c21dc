"""Ray tracing through a ``.svdag`` on OpenCL (``opencl/svdag_opencl/trace.cl``).

The kernels read the file's payload (docs/format.md) with one change made at upload
(:func:`pack_words`): every child pointer carries its child's 8-bit mask in its
top byte, so that a descent is one dependent load rather than two, and the nodes
below the root lose their mask words. Payloads of ``2^24`` words or more do not
leave room for it: they are uploaded as they are and traced by the kernels built
with ``-DTRACE_UNPACKED``. A DAG is uploaded
once: :func:`load_dag` keeps a small per-process cache of payloads already on
the device, keyed by the payload's content (depth, word count, CRC-32 and
Adler-32) and the layout, with the box of their set voxels (:func:`occupied_box`):
the kernels trace a ray only where it crosses that box.

Coordinates: rays are given in *mesh coordinates* (those of the uploaded mesh,
the file's ``grid.origin`` / ``grid.voxel_size``). They are mapped on the host,
in double precision, to *grid coordinates*, where voxel ``(i, j, k)`` is the
closed box ``[i, i+1] x [j, j+1] x [k, k+1]`` and the grid is ``[0, N]^3``,
``N = 2^depth``: ``g = (o - origin) / voxel_size`` and ``d / voxel_size``, so
that the ray parameter ``t`` is the same in both; then rounded to float32 for
the kernel.

A ray's result is the smallest ``t >= 0`` at which it is inside a set voxel
(``0`` when its origin is inside one), that voxel and the axis of the face it
entered through; ``t = inf``, voxel ``(-1, -1, -1)`` for a miss, including a
first hit beyond ``t_max``.
"""

from __future__ import annotations

import mmap
import threading
import zlib
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pyopencl as cl
from numpy.typing import ArrayLike, NDArray
from svdag_opencl.constants import PACKED_INDEX_BITS, TRACE_MAX_DEPTH
from svdag_opencl.device import get_context

from svdag.format import SvdagFile, decode
from svdag.grid import Grid

MAX_DEPTH = TRACE_MAX_DEPTH  # integer plane coordinates stay exact in float32 (2^24)
CACHE_ENTRIES = 8
CACHE_BYTES = 2 << 30
CHUNK_RAYS = 1 << 22  # rays per kernel launch (bounds the device buffers)
# Rays per work-item of trace_rays_simd (2 x 16 lanes refilled, ~11 KiB of private
# state): at most RAYS_PER_ITEM (fewer lanes idle at the ends), at least
# MIN_RAYS_PER_ITEM, so that each compute unit gets ITEMS_PER_UNIT work-items. One
# work-item a work-group: under PoCL's CPU driver larger ones ran slower (4-14 %).
RAYS_PER_ITEM = 4096
MIN_RAYS_PER_ITEM = 256
ITEMS_PER_UNIT = 8
HUGE_PAGE = 1 << 21  # bytes: the alignment of the DAG's device words on CPU devices
KERNELS = ("simd", "scalar")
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


class Hits(NamedTuple):
    """Results of tracing ``n`` rays.

    Attributes:
        t: (n,) float32, the ray parameter of the first hit (entry of the hit voxel's
            box; 0 when the origin is inside it); ``inf`` for a miss.
        voxel: (n, 3) int32, ``(i, j, k)`` of the hit voxel, ``-1`` for a miss.
        axis: (n,) int8, axis (0, 1, 2) of the voxel face the ray entered through
            (the face's normal is ``-sign(direction[axis])`` along it); ``-1`` when the
            origin is inside the hit voxel, and for a miss.
    """

    t: NDArray[np.float32]
    voxel: NDArray[np.int32]
    axis: NDArray[np.int8]


_cache: OrderedDict[tuple[int, ...], tuple[Any, Box]] = OrderedDict()  # (buffer, box)
_cache_lock = threading.Lock()


_kernels = threading.local()  # this thread's kernel objects, by (name, options)


def get_kernel(name: str, options: tuple[str, ...] = ()) -> Any:
    """The kernel ``name`` of ``trace.cl`` built with ``options``: one object per
    thread (a kernel's arguments are state, so threads must not share it), kept for
    the thread's next calls (creating one costs about half a millisecond)."""
    cache: dict[tuple[str, tuple[str, ...]], Any] | None = getattr(_kernels, "cache", None)
    if cache is None:
        cache = _kernels.cache = {}
    kern = cache.get((name, options))
    if kern is None:
        kern = cl.Kernel(get_context().program("trace", options), name)
        cache[(name, options)] = kern
    return kern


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
    for level in range(depth - 2):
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
        last = 2 if level + 1 == depth - 2 else 1  # a leaf is two words
        if np.any(ptrs > n - last):
            raise ValueError(f"level {level}: a pointer points past the payload's {n} words")
        yield level, slots, ptrs
        starts = np.unique(ptrs)
    if depth > 2 and starts.size and int(starts.max()) > n - 2:
        raise ValueError(f"a leaf runs past the payload's {n} words")


def occupied_box(words: NDArray[np.uint32], depth: int) -> Box:
    """The smallest box of voxels that holds every set voxel of a payload.

    Returns:
        ``(lo, hi)``: per axis the lowest coordinate of a set voxel and one more than
        the highest (voxels ``lo <= (i, j, k) < hi``); ``((0, 0, 0), (0, 0, 0))`` for
        an empty grid.
    """
    w = np.asarray(words, dtype=np.uint32)
    empty = w.size < 2 or (w[0] == 0 and (depth > 2 or w[1] == 0))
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
    for level in range(depth - 2):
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
        if level + 1 < depth - 2:
            keep[ptrs] = False  # the mask words of the interior nodes below the root
    index = np.cumsum(keep) - 1  # of each kept word in the new layout
    out = words.astype(np.uint32, copy=True)
    for level, slots, ptrs in levels:
        if level + 1 < depth - 2:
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


def trace_grid(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
    *,
    kernel: str = "simd",
    options: tuple[str, ...] = (),
) -> Hits:
    """Trace rays given in grid coordinates (voxels; the grid is ``[0, 2^depth]^3``).

    Args:
        dag: the DAG (see :func:`load_dag`).
        origins: (n, 3) ray origins, grid coordinates (used as float32).
        directions: (n, 3) ray directions, voxels per unit of ``t`` (float32); need not be
            normalized; zero components are fine (a zero vector is a miss).
        t_max: scalar or (n,): hits with ``t > t_max`` count as misses.
        kernel: ``"simd"`` (``trace_rays_simd``, 16 rays per work-item, the fast one) or
            ``"scalar"`` (``trace_rays``, one ray per work-item); same results bit for bit.
        options: extra OpenCL build options (``("-DTRACE_NO_GATHER",)`` takes the
            portable path of ``trace_rays_simd`` on AVX-512 machines too).

    Returns:
        The :class:`Hits` of the ``n`` rays.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, not {kernel!r}")
    d_dag = load_dag(dag)
    o = np.ascontiguousarray(np.asarray(origins, dtype=np.float32).reshape(-1, 3))
    d = np.ascontiguousarray(np.asarray(directions, dtype=np.float32).reshape(-1, 3))
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
    n = o.shape[0]
    # (A zero direction is a miss: the kernels see to it.)
    limit = np.asarray(t_max, dtype=np.float32)
    # One t_max for all (the kernels' t_max_step 0), or one a ray.
    each = limit.ndim > 0
    tm = np.ascontiguousarray(np.broadcast_to(limit, (n,))) if each else limit.reshape(1)
    t_out = np.empty(n, dtype=np.float32)
    voxel_out = np.empty((n, 3), dtype=np.int32)
    axis_out = np.empty(n, dtype=np.int8)
    if n == 0:
        return Hits(t_out, voxel_out, axis_out)
    dev = get_context()
    simd = kernel == "simd"
    k = get_kernel("trace_rays_simd" if simd else "trace_rays", (*d_dag.build_options, *options))
    # The device works in the host arrays themselves (a CPU device: no copies); mapping
    # the outputs after the kernel makes its writes visible wherever that is not so.
    mf = cl.mem_flags
    ins, outs = mf.READ_ONLY | mf.USE_HOST_PTR, mf.WRITE_ONLY | mf.USE_HOST_PTR
    for start in range(0, n, CHUNK_RAYS):
        stop = min(n, start + CHUNK_RAYS)
        m = stop - start
        b_in = [
            cl.Buffer(dev.context, ins, hostbuf=a)
            for a in (o[start:stop], d[start:stop], tm[start:stop] if each else tm)
        ]
        host_out: list[NDArray[Any]] = [
            t_out[start:stop],
            voxel_out[start:stop],
            axis_out[start:stop],
        ]
        b_out = [cl.Buffer(dev.context, outs, hostbuf=a) for a in host_out]
        if simd:
            enqueue_simd(k, d_dag, m, b_in, b_out, t_max_each=each)
        else:
            k.set_args(
                d_dag.words,
                np.int32(d_dag.depth),
                *box_args(d_dag),
                *b_in,
                np.int32(each),
                np.int32(m),
                *b_out,
            )
            cl.enqueue_nd_range_kernel(dev.queue, k, (-(-m // 64) * 64,), (64,))
        for buf, a in zip(b_out, host_out, strict=True):
            mapped, _ = cl.enqueue_map_buffer(
                dev.queue, buf, cl.map_flags.READ, 0, a.shape, a.dtype
            )
            mapped.base.release(dev.queue)
    dev.queue.finish()
    return Hits(t_out, voxel_out, axis_out)


def box_args(d_dag: DeviceDag) -> tuple[NDArray[Any], NDArray[Any]]:
    """The kernels' ``box_lo`` and ``box_hi`` arguments (``int4``) of a DAG's box."""
    lo, hi = d_dag.box
    return np.array([*lo, 0], dtype=np.int32), np.array([*hi, 0], dtype=np.int32)


def enqueue_simd(
    kernel: Any,
    d_dag: DeviceDag,
    count: int,
    rays: Sequence[Any],
    hits: Sequence[Any],
    *,
    t_max_each: bool = True,
) -> None:
    """Enqueue ``trace_rays_simd`` (``kernel``, of ``d_dag``'s program) on device buffers.

    Args:
        count: the number of rays.
        rays: buffers of the origins and directions ((count, 3) float32, grid
            coordinates) and of t_max ((count,) float32, or (1,) for every ray when not
            ``t_max_each``).
        hits: buffers for t, voxel and axis ((count,) float32, (count, 3) int32,
            (count,) int8: as :class:`Hits`).
    """
    dev = get_context()
    per_item = rays_per_item(count, int(dev.device.max_compute_units))
    kernel.set_args(
        d_dag.words,
        np.int32(d_dag.depth),
        *box_args(d_dag),
        *rays,
        np.int32(t_max_each),
        np.int32(count),
        np.int32(per_item),
        *hits,
    )
    cl.enqueue_nd_range_kernel(dev.queue, kernel, (-(-count // per_item),), (1,))


def rays_per_item(count: int, units: int) -> int:
    """Rays per work-item of ``trace_rays_simd`` for ``count`` rays on ``units`` compute
    units (see :data:`RAYS_PER_ITEM`)."""
    share = -(-count // (ITEMS_PER_UNIT * max(units, 1)))
    return max(MIN_RAYS_PER_ITEM, min(RAYS_PER_ITEM, share))


def trace(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
) -> Hits:
    """Trace rays given in mesh coordinates.

    Args:
        dag: the DAG (see :func:`load_dag`).
        origins: (n, 3) ray origins, mesh coordinates.
        directions: (n, 3) ray directions, mesh units per unit of ``t`` (need not be
            normalized; zero components are fine).
        t_max: scalar or (n,), in units of ``t``: hits with ``t > t_max`` are misses.

    Returns:
        The :class:`Hits`; ``t`` is in the same units as ``t_max`` (the hit point is
        ``origin + t * direction``).
    """
    d_dag = load_dag(dag)
    g_o, g_d = d_dag.grid.to_grid(origins, directions)
    return trace_grid(d_dag, g_o, g_d, t_max)


def trace_rays(
    dag: DagSource | DeviceDag,
    origins: ArrayLike,
    directions: ArrayLike,
    t_max: ArrayLike = np.inf,
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """First hits of rays in mesh coordinates: ``(t (n,) float32, voxel (n, 3) int32)``.

    The same as :func:`trace` without the face axis.
    """
    hits = trace(dag, origins, directions, t_max)
    return hits.t, hits.voxel
