"""The optional compiled queries: ``DAG.raycast``'s walk and ``DAG.contains``' descent,
compiled with numba and run in parallel over the queries.

Used by a local ``DAG`` when numba is installed (``pip install 'svdag[fast]'``) and the
environment variable ``SVDAG_NO_NUMBA`` is not set; the client works the same without
it, with numpy (:func:`svdag._rays.entries`, :func:`svdag._rays.cast`,
:func:`svdag._words.locate`). Both give the same answers, bit for bit: the compiled
code runs the numpy code's float64 operations in the same order, one ray at a time.

The ray walk is a stack-based hierarchical DDA: each ray keeps its path from the root
(the stack, one node word a level); it descends, from the deepest node it still
shares with the previous voxel, to the largest empty cube (an absent child of the
node's mask, or an empty 2x2x2 block or voxel of a leaf) or to the set voxel at its
current voxel; an empty cube is left through its exit face (ray/box slabs, as
:func:`svdag._rays.leave_cube`), and the ray pops to the deepest node that holds the
voxel beyond (the highest bit in which the two voxels differ), whose word is on the
stack. Rays are handed out in blocks of :data:`BLOCK` to numba's threads.

It reads the payload words as they are, without bounds checks: only for a payload that
passed the structure checks (:func:`svdag._scan.scan`).

May import: numpy (and numba, when present).
"""

from __future__ import annotations

import importlib
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag._words import SUBBLOCK as _SUB

__all__ = ["BLOCK", "available", "cast", "locate", "scan_level"]

MASK_BITS, TILING, EMPTY, POINTER = 1, 2, 4, 8
"""The failure flags of :func:`scan_level` (checks 20, 21, 23 and 24)."""

BLOCK = 2048
"""Queries a numba thread takes at a time (each block allocates its stack once)."""
PARTS = min(4, os.cpu_count() or 1)
"""Threads that scan one large level (the compiled scan releases the GIL)."""
PART_WORDS = 1 << 22
"""Levels of fewer words are scanned by one thread."""

_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.int64)


def _descend(words: Any, depth: int, path: Any, start: int, x: int, y: int, z: int) -> Any:
    """The cube of voxel (x, y, z) from level ``start`` down (``path[start]`` is its
    node there): ``(ls, deepest)``, ``ls`` -1 for a set voxel, else the empty cube's
    log2 side; ``path`` filled below ``start`` down to level ``deepest``."""
    p = path[start]
    for li in range(start, depth - 2):
        shift = depth - 1 - li
        octant = ((x >> shift) & 1) | (((y >> shift) & 1) << 1) | (((z >> shift) & 1) << 2)
        m = np.int64(words[p])
        if (m >> octant) & 1 == 0:
            return shift, li
        p = np.int64(words[p + 1 + _POPCOUNT8[m & ((1 << octant) - 1)]])
        path[li + 1] = p
    leaf = np.uint64(words[p]) | (np.uint64(words[p + 1]) << np.uint64(32))
    bit = np.uint64((x & 3) + 4 * (y & 3) + 16 * (z & 3))
    if (leaf >> bit) & np.uint64(1):
        return -1, depth - 2
    sub = ((x & 3) >> 1) | (((y & 3) >> 1) << 1) | (((z & 3) >> 1) << 2)
    return (1 if leaf & _SUB[sub] == 0 else 0), depth - 2


def _slab(o: float, d: float, n: float) -> Any:
    """One axis of :func:`svdag._rays.entries`: the ray's (t_lo, t_hi) for the slab
    ``0 <= x < n`` (grid coordinates)."""
    if d > 0:
        return -o / d, (n - o) / d
    if d < 0:
        return (n - o) / d, -o / d
    return (-np.inf if 0 <= o < n else np.inf), np.inf


def _start(o: Any, d: Any, n: float, t_max: float) -> Any:
    """:func:`svdag._rays.entries` of one ray (grid coordinates ``o``, ``d``: (3,)):
    ``(t, x, y, z)``, its entry and the voxel entered; ``t`` inf when it does not
    enter within ``t_max``."""
    lo0, hi0 = _slab(o[0], d[0], n)
    lo1, hi1 = _slab(o[1], d[1], n)
    lo2, hi2 = _slab(o[2], d[2], n)
    t = max(max(max(lo0, lo1), lo2), 0.0)
    finite = np.isfinite(o[0]) and np.isfinite(o[1]) and np.isfinite(o[2])
    finite = finite and np.isfinite(d[0]) and np.isfinite(d[1]) and np.isfinite(d[2])
    if not (finite and t < min(min(hi0, hi1), hi2) and t <= t_max):
        return np.inf, -1, -1, -1
    return t, _cell(o[0], d[0], t, n), _cell(o[1], d[1], t, n), _cell(o[2], d[2], t, n)


def _cell(o: float, d: float, t: float, n: float) -> Any:
    """The voxel coordinate of ``o + t d`` on one axis, clipped into the grid."""
    p = o if d == 0 else o + t * d
    return np.int64(min(max(np.floor(p), 0.0), n - 1))


def _face(o: float, d: float, v: int, ls: int) -> float:
    """The t of the exit face of the cube of side ``2^ls`` holding ``v`` on one axis."""
    lo = (v >> ls) << ls
    if d > 0:
        return (lo + (1 << ls) - o) / d
    if d < 0:
        return (lo - o) / d
    return np.inf


def _beyond(o: float, d: float, v: int, ls: int, t: float, exits: bool) -> Any:
    """The voxel past the cube on one axis (:func:`svdag._rays.leave_cube`): out
    through the face where ``exits``, else where the ray is at ``t``, inside the cube
    and never back along the ray."""
    side = 1 << ls
    lo = (v >> ls) << ls
    if exits:
        return lo - 1 if d < 0 else lo + side
    p = o if d == 0 else o + t * d
    q = np.int64(min(max(np.floor(p), float(lo)), float(lo + side - 1)))
    if d > 0:
        return max(q, v)
    if d < 0:
        return min(q, v)
    return v


def _pop(depth: int, deepest: int, diff: int) -> int:
    """The deepest level whose node holds two voxels whose coordinates differ in the
    bits ``diff`` and lies on the walked path (down to level ``deepest``)."""
    if diff == 0:
        return deepest
    high = 0
    while diff > 1:
        diff >>= 1
        high += 1
    return min(deepest, max(0, depth - 1 - high - 1))


def _trace(words: Any, depth: int, path: Any, o: Any, d: Any, t: float, x: int, y: int,
           z: int, t_max: float) -> Any:  # fmt: skip
    """One ray from voxel (x, y, z), entered at ``t``: ``(t, x, y, z)``, the hit voxel
    and its entry; ``t`` inf for a miss."""
    res = 1 << depth
    start = 0
    while True:
        ls, deepest = _descend(words, depth, path, start, x, y, z)
        if ls < 0:
            return t, x, y, z
        f0, f1, f2 = _face(o[0], d[0], x, ls), _face(o[1], d[1], y, ls), _face(o[2], d[2], z, ls)
        axis = 0 if f0 <= f1 and f0 <= f2 else (1 if f1 <= f2 else 2)
        best = min(min(f0, f1), f2)
        wx = _beyond(o[0], d[0], x, ls, best, axis == 0)
        wy = _beyond(o[1], d[1], y, ls, best, axis == 1)
        wz = _beyond(o[2], d[2], z, ls, best, axis == 2)
        t = max(t, best)
        if not (np.isfinite(t) and t <= t_max):
            return np.inf, x, y, z
        if not (0 <= wx < res and 0 <= wy < res and 0 <= wz < res):
            return np.inf, x, y, z
        start = _pop(depth, deepest, (x ^ wx) | (y ^ wy) | (z ^ wz))
        x, y, z = wx, wy, wz


def _cast(words: Any, depth: int, om: Any, dm: Any, origin: Any, size: float, t_max: float,
          t_out: Any, v_out: Any) -> None:  # fmt: skip
    """Every ray (mesh coordinates ``om``, ``dm``: (m, 3)) into ``t_out``, ``v_out``."""
    m = om.shape[0]
    n = float(1 << depth)
    for b in _prange((m + BLOCK - 1) // BLOCK):
        path = np.zeros(depth, dtype=np.int64)
        o, d = np.empty(3), np.empty(3)
        for r in range(b * BLOCK, min(m, (b + 1) * BLOCK)):
            for a in range(3):
                o[a] = (om[r, a] - origin[a]) / size
                d[a] = dm[r, a] / size
            t, x, y, z = _start(o, d, n, t_max)
            if t < np.inf:
                t, x, y, z = _trace(words, depth, path, o, d, t, x, y, z, t_max)
            if t < np.inf:
                t_out[r] = t
                v_out[r, 0], v_out[r, 1], v_out[r, 2] = x, y, z


def _locate(words: Any, depth: int, v: Any, out: Any) -> None:
    """:func:`svdag._words.locate` of every voxel of ``v`` ((m, 3)) into ``out``."""
    m = v.shape[0]
    for b in _prange((m + BLOCK - 1) // BLOCK):
        path = np.zeros(depth, dtype=np.int64)
        for r in range(b * BLOCK, min(m, (b + 1) * BLOCK)):
            out[r] = _descend(words, depth, path, 0, v[r, 0], v[r, 1], v[r, 2])[0]


def _scan(words: Any, off: int, j0: int, j1: int, bits: Any, next_off: int, next_n: int,
          pointed: Any, li: int) -> Any:  # fmt: skip
    """Words ``j0 .. j1 - 1`` of one interior level (word ``off`` + j; ``j0`` a node start)
    through checks 20, 21, 23 and 24 in one pass (see scan_level)."""
    carry: Any = off + j0
    fail = 0
    root_mask: Any = -1
    for j in range(j0, j1):
        word = np.int64(words[off + j])
        if (bits[j >> 3] >> (j & 7)) & 1:
            if word >> 8:
                fail |= MASK_BITS
            if li == 0 and j == 0:
                root_mask = word
            if off + j != carry:
                fail |= TILING
            carry = off + j + 1 + _POPCOUNT8[word & 0xFF]
            if word == 0 and (li > 0 or root_mask != 0):
                fail |= EMPTY
        else:
            rel = word - next_off
            if rel < 0 or rel >= next_n:
                fail |= POINTER
            else:
                pointed[rel] = 1
    return fail, carry, root_mask


def _load() -> Any:
    """The compiled entry points, or None without numba (or with ``SVDAG_NO_NUMBA``)."""
    global _prange
    if os.environ.get("SVDAG_NO_NUMBA"):
        return None
    try:
        numba = importlib.import_module("numba")
    except ImportError:
        return None
    _prange = numba.prange
    jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    glb = globals()
    helpers = ("_descend", "_slab", "_start", "_cell", "_face", "_beyond", "_pop", "_trace")
    for name in (*helpers, "_scan"):
        glb[name] = jit(glb[name])
    par = numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
    return {"cast": par(_cast), "locate": par(_locate)}


_prange: Any = range
_compiled: Any = None
_tried = False


def available() -> bool:
    """Whether the compiled code can be used (numba importable, not switched off)."""
    global _compiled, _tried
    if not _tried:
        _compiled, _tried = _load(), True
    return _compiled is not None


def scan_level(
    words: NDArray[np.uint32],
    offset: int,
    size: int,
    bits: NDArray[np.uint8],
    next_offset: int,
    next_size: int,
    pointed: NDArray[np.uint8],
    level: int,
) -> tuple[int, int, int]:
    """Checks 20, 21, 23 and 24 of interior level ``level`` (words ``offset`` +
    ``size``, node starts ``bits`` as in :class:`svdag._words.LevelStarts`) in one
    pass, marking each pointer's target in ``pointed`` (one byte a word of the next
    level, ``next_offset`` + ``next_size``).

    Returns:
        ``(failed, end, root)``: the flags of the checks that failed (:data:`TILING`,
        ...), where the last node ends, and the root's mask (level 0; else -1).
    """
    assert available()
    cuts = _cuts(bits, size, PARTS if size >= PART_WORDS else 1)

    def part(k: int) -> tuple[int, int, int]:
        out = _scan(
            words, offset, cuts[k], cuts[k + 1], bits, next_offset, next_size, pointed, level
        )
        return int(out[0]), int(out[1]), int(out[2])

    if len(cuts) == 2:
        return part(0)
    threads = min(len(cuts) - 1, os.cpu_count() or 1)
    with ThreadPoolExecutor(threads, thread_name_prefix="svdag-scan") as pool:
        parts = list(pool.map(part, range(len(cuts) - 1)))
    fail = 0
    for k, (flags, end, _) in enumerate(parts):
        fail |= flags
        if k + 1 < len(parts) and end != offset + cuts[k + 1]:
            fail |= TILING  # a node of part k runs past the next part's first node
    return fail, parts[-1][1], parts[0][2]


def _cuts(bits: NDArray[np.uint8], size: int, parts: int) -> list[int]:
    """Word indices that split a level into about ``parts`` runs of whole nodes: 0, the
    first node start (from the level's start bitmap) at or after each ``k size / parts``,
    ``size``."""
    cuts = [0]
    for k in range(1, parts):
        j = _first_start(bits, max(k * size // parts, cuts[-1] + 1))
        if j < 0 or j >= size:
            break
        cuts.append(j)
    cuts.append(size)
    return cuts


def _first_start(bits: NDArray[np.uint8], at: int) -> int:
    """The first set bit at or after ``at`` of a little-endian bitmap, or -1."""
    byte = at >> 3
    if byte >= bits.size:
        return -1
    head = int(bits[byte]) >> (at & 7)
    if head:
        return at + (head & -head).bit_length() - 1
    rest = np.flatnonzero(bits[byte + 1 :])
    if rest.size == 0:
        return -1
    b = byte + 1 + int(rest[0])
    v = int(bits[b])
    return b * 8 + (v & -v).bit_length() - 1


def cast(
    words: NDArray[np.uint32],
    depth: int,
    origins: NDArray[np.float64],
    directions: NDArray[np.float64],
    origin: NDArray[np.float64],
    voxel_size: float,
    t_max: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The first set voxel along each ray: :func:`svdag._rays.entries` and
    :func:`svdag._rays.cast` in one compiled pass.

    Args:
        words: the payload.
        depth: the grid's depth.
        origins, directions: (m, 3) float64, the rays in mesh coordinates.
        origin: (3,) float64, the grid's origin (mesh coordinates).
        voxel_size: the voxel's edge in mesh units.
        t_max: hits farther than this are misses.

    Returns:
        (m,) float64 entry parameter of the hit voxel, ``inf`` for a miss, and (m, 3)
        int64 hit voxels, -1 for a miss.
    """
    assert available()
    m = origins.shape[0]
    t_out = np.full(m, np.inf)
    v_out = np.full((m, 3), -1, dtype=np.int64)
    if m:
        _compiled["cast"](
            words, depth, origins, directions, origin, float(voxel_size), float(t_max),
            t_out, v_out,
        )  # fmt: skip
    return t_out, v_out


def locate(words: NDArray[np.uint32], depth: int, v: NDArray[np.int64]) -> NDArray[np.int64]:
    """:func:`svdag._words.locate`, compiled and parallel: (m,) int64, -1 where voxel
    ``v[i]`` ((m, 3) int64, each in the grid) is set, else the log2 side of the
    largest empty cube holding it."""
    assert available()
    out = np.empty(v.shape[0], dtype=np.int64)
    if v.shape[0]:
        _compiled["locate"](words, depth, np.ascontiguousarray(v), out)
    return out
