"""The builder's colour encoder: per-voxel colours, in pieces, to an SVCC stream.

The stream's layout is :mod:`svdag.colors`'s; :class:`ColorEncoder` takes the colours in
the DAG's depth-first voxel order, in pieces of any size, and gives the stream at the end.
(First version: it gathers the pieces and calls :func:`svdag.colors.encode`.)
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from svdag import colors

__all__ = ["ColorEncoder"]


class ColorEncoder:
    """Encodes colours given in pieces into one SVCC stream.

    Args:
        max_error: ``E``, 0..255: every channel of every decoded colour is within ``E`` of
            its input (0: lossless).

    Raises:
        ValueError: ``max_error`` is not an integer in 0..255.
    """

    def __init__(self, max_error: int) -> None:
        if isinstance(max_error, bool) or not isinstance(max_error, int | np.integer):
            raise ValueError(f"max_error must be an integer, not {type(max_error).__name__}")
        if not 0 <= int(max_error) <= 255:
            raise ValueError(f"max_error must be 0..255, not {max_error}")
        self._error = int(max_error)
        self._pieces: list[NDArray[np.uint8]] = []
        self._count = 0
        self._seconds = 0.0
        self._finished = False

    @property
    def count(self) -> int:
        """Colours added so far."""
        return self._count

    @property
    def encode_seconds(self) -> float:
        """Seconds spent encoding so far (in :meth:`add` and :meth:`finish`)."""
        return self._seconds

    def add(self, colors: NDArray[np.uint8]) -> None:
        """Append ``colors``, (k, 3) uint8 sRGB, the next ``k`` voxels in depth-first order.

        Raises:
            ValueError: ``colors`` is not (k, 3) uint8, or the stream is finished.
        """
        rgb = np.asarray(colors)
        if rgb.dtype != np.uint8 or rgb.ndim != 2 or rgb.shape[1] != 3:
            raise ValueError(f"colors must be a (k, 3) uint8 array, not {rgb.dtype} {rgb.shape}")
        if self._finished:
            raise ValueError("the colour stream is already finished")
        self._pieces.append(rgb.copy())
        self._count += len(rgb)

    def finish(self) -> bytes:
        """The SVCC stream of every colour added (once).

        Raises:
            ValueError: the stream is already finished.
        """
        if self._finished:
            raise ValueError("the colour stream is already finished")
        self._finished = True
        start = time.perf_counter()
        rgb = np.concatenate(self._pieces) if self._pieces else np.zeros((0, 3), np.uint8)
        self._pieces = []
        data = colors.encode(rgb, self._error)
        self._seconds += time.perf_counter() - start
        return data
