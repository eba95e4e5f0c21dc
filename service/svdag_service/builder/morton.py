"""Morton (Z-order) codes of 3-D integer coordinates.

Bit ``3 b`` of a code is bit ``b`` of x, ``3 b + 1`` of y, ``3 b + 2`` of z, so the
low three bits of a node's code are its child index ``dx | dy << 1 | dz << 2``
(docs/format.md) and ``code >> 3`` is its parent's code. Up to 21 bits per axis.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_SPREAD = (
    (np.uint64(32), np.uint64(0x001F00000000FFFF)),
    (np.uint64(16), np.uint64(0x001F0000FF0000FF)),
    (np.uint64(8), np.uint64(0x100F00F00F00F00F)),
    (np.uint64(4), np.uint64(0x10C30C30C30C30C3)),
    (np.uint64(2), np.uint64(0x1249249249249249)),
)


def _spread(v: NDArray[np.uint64]) -> NDArray[np.uint64]:
    v = v & np.uint64(0x1FFFFF)
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask
    return v


def _compact(v: NDArray[np.uint64]) -> NDArray[np.uint64]:
    v = v & np.uint64(0x1249249249249249)
    masks = [*[mask for _, mask in _SPREAD[:-1]][::-1], np.uint64(2097151)]
    for (shift, _), mask in zip(reversed(_SPREAD), masks, strict=True):
        v = (v | (v >> shift)) & mask
    return v


def encode(ijk: ArrayLike) -> NDArray[np.uint64]:
    """Codes of (n, 3) non-negative integer coordinates (each < 2^21): shape (n,) uint64."""
    a = np.asarray(ijk)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"coordinates must have shape (n, 3), not {a.shape}")
    u = a.astype(np.uint64)
    x, y, z = _spread(u[:, 0]), _spread(u[:, 1]), _spread(u[:, 2])
    out: NDArray[np.uint64] = x | (y << np.uint64(1)) | (z << np.uint64(2))
    return out


def decode(codes: ArrayLike) -> NDArray[np.int64]:
    """Coordinates (n, 3) int64 of (n,) codes."""
    c = np.asarray(codes, dtype=np.uint64)
    out = np.empty((c.shape[0], 3), dtype=np.int64)
    for axis in range(3):
        out[:, axis] = _compact(c >> np.uint64(axis)).astype(np.int64)
    return out
