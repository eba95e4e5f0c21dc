"""The optional compiled ray walk: :func:`svdag._rays.cast` ray by ray with numba.

Used by ``DAG.raycast`` when numba is installed (``pip install 'svdag[fast]'``) and the
environment variable ``SVDAG_NO_NUMBA`` is not set; the client works the same without
it, with the numpy walk. Both run the same steps with the same float64 operations in
the same order (the numpy walk's :func:`svdag._rays.leave_cube`, one ray at a time), so
they give the same answers; the compiled walk also keeps each ray's path from the
root and, moving to the next voxel, re-descends only below the deepest node the two
voxels share, which gives the same cube as a descent from the root.

It reads the payload words as they are, without bounds checks: only for a payload that
passed the structure checks (:func:`svdag._scan.scan`).

May import: numpy (and numba, when present).
"""

from __future__ import annotations

import importlib
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag._words import SUBBLOCK as _SUB

__all__ = ["available", "scan_level", "walk"]

MASK_BITS, TILING, EMPTY, POINTER = 1, 2, 4, 8
"""The failure flags of :func:`scan_level` (checks 20, 21, 23 and 24)."""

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


def _leave(o: Any, d: Any, t: float, v: Any, ls: int, w: Any) -> float:
    """:func:`svdag._rays.leave_cube` of one ray: fills ``w``, returns the new ``t``."""
    side = 1 << ls
    best = np.inf
    axis = 0
    for a in range(3):
        lo = (v[a] >> ls) << ls
        if d[a] > 0:
            face = (lo + side - o[a]) / d[a]
        elif d[a] < 0:
            face = (lo - o[a]) / d[a]
        else:
            face = np.inf
        if a == 0 or face < best:
            best, axis = face, a
    for a in range(3):
        lo = (v[a] >> ls) << ls
        p = o[a] if d[a] == 0 else o[a] + best * d[a]
        q = np.int64(min(max(np.floor(p), lo), lo + side - 1))
        if d[a] > 0:
            q = max(q, v[a])
        elif d[a] < 0:
            q = min(q, v[a])
        else:
            q = v[a]
        w[a] = q
    lo = (v[axis] >> ls) << ls
    w[axis] = lo - 1 if d[axis] < 0 else lo + side
    return max(t, best)


def _shared(depth: int, deepest: int, v: Any, w: Any) -> int:
    """The deepest level whose node holds both voxels and lies on the walked path."""
    diff = (v[0] ^ w[0]) | (v[1] ^ w[1]) | (v[2] ^ w[2])
    high = 0
    while diff > 1:
        diff >>= 1
        high += 1
    return min(deepest, max(0, depth - 1 - high - 1)) if diff else deepest


def _walk(words: Any, depth: int, o: Any, d: Any, t0: Any, v0: Any, t_max: float, res: int,
          t_out: Any, v_out: Any) -> None:  # fmt: skip
    for r in _prange(o.shape[0]):
        path = np.zeros(depth, dtype=np.int64)
        v = v0[r].copy()
        w = np.empty(3, dtype=np.int64)
        t = t0[r]
        start = 0
        while True:
            ls, deepest = _descend(words, depth, path, start, v[0], v[1], v[2])
            if ls < 0:
                t_out[r] = t
                v_out[r, :] = v
                break
            t = _leave(o[r], d[r], t, v, ls, w)
            if not (np.isfinite(t) and t <= t_max):
                break
            if not (0 <= w[0] < res and 0 <= w[1] < res and 0 <= w[2] < res):
                break
            start = _shared(depth, deepest, v, w)
            v[:] = w


def _scan(words: Any, off: int, n: int, bits: Any, next_off: int, next_n: int,
          pointed: Any, li: int) -> Any:  # fmt: skip
    """One interior level's checks 20, 21, 23 and 24 in one pass (see scan_level)."""
    carry: Any = off
    fail = 0
    root_mask: Any = -1
    for j in range(n):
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
    """The compiled walk, or None without numba (or with ``SVDAG_NO_NUMBA`` set)."""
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
    for name in ("_descend", "_leave", "_shared", "_scan"):
        glb[name] = jit(glb[name])
    return numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)(_walk)


_prange: Any = range
_compiled: Any = None
_tried = False


def available() -> bool:
    """Whether the compiled walk can be used (numba importable, not switched off)."""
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
    fail, carry, root = _scan(words, offset, size, bits, next_offset, next_size, pointed, level)
    return int(fail), int(carry), int(root)


def walk(
    words: NDArray[np.uint32],
    depth: int,
    o: NDArray[np.float64],
    d: NDArray[np.float64],
    t: NDArray[np.float64],
    v: NDArray[np.int64],
    t_max: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The first set voxel of each ray from its entry (``svdag._rays.Entries``' o, d,
    t, v: (m, 3), (m, 3), (m,), (m, 3)): (m,) t, ``inf`` for a miss, and (m, 3) voxels,
    -1 for a miss."""
    assert available()
    m = o.shape[0]
    t_out = np.full(m, np.inf)
    v_out = np.full((m, 3), -1, dtype=np.int64)
    if m:
        _compiled(words, depth, o, d, t, v, float(t_max), 1 << depth, t_out, v_out)
    return t_out, v_out
