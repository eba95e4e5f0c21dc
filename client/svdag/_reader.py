"""The queries of a DAG on its payload words: the part of :class:`svdag.DAG` that a
remote DAG (:mod:`svdag.remote`) shares.

:class:`DagQueries` answers point membership, ray casts, dense sub-boxes, voxel counts,
voxel enumeration and colours from a :class:`~svdag._words.Words` source (a mapped
file, bytes in memory or a page cache of HTTP ranges) and the file's header, through
:mod:`svdag._words`; nothing is converted to per-node arrays.

May import: numpy and the modules of :mod:`svdag` below :mod:`svdag.dag`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from svdag import _fast, _rays
from svdag import _words as wq
from svdag.colors import ColorStream
from svdag.format import LevelInfo
from svdag.grid import Grid

__all__ = ["MAX_DENSE_RESOLUTION", "ColoredHits", "DagQueries", "Hits"]

MAX_DENSE_RESOLUTION = 512
"""to_dense's limit: the whole grid up to 512^3, a box of at most 512^3 voxels."""

Hits = tuple[NDArray[np.float64], NDArray[np.int64]]
ColoredHits = tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.uint8]]
BoxLike = ArrayLike
_BIT64 = np.arange(64, dtype=np.uint64)


def as_voxels(a: ArrayLike, resolution: int) -> NDArray[np.int64]:
    """(..., 3) integer voxel indices as int64, each checked to lie in the grid."""
    arr = np.asarray(a)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"voxels must have shape (n, 3), not {arr.shape}")
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"voxels must be integer indices, not {arr.dtype}")
    outside = np.flatnonzero(np.any((arr < 0) | (arr >= resolution), axis=-1).reshape(-1))
    if outside.size:
        i, j, k = arr.reshape(-1, 3)[outside[0]].tolist()
        raise ValueError(f"voxel ({i}, {j}, {k}) is outside the {resolution}^3 grid")
    return arr.astype(np.int64)


def as_box(box: BoxLike, resolution: int) -> wq.Box:
    """``box`` as (lo, hi) int64 (3,) arrays: ``[[i0, j0, k0], [i1, j1, k1]]``, voxels
    ``lo <= v < hi``, inside the grid (``0 <= lo <= hi <= resolution``)."""
    arr = np.asarray(box)
    if arr.shape != (2, 3) or (arr.size and arr.dtype.kind not in "iu"):
        raise ValueError(
            f"box must be integer voxel corners [[i0, j0, k0], [i1, j1, k1]], not {arr!r}"
        )
    lo, hi = arr.astype(np.int64)
    if np.any(lo < 0) or np.any(hi > resolution) or np.any(lo > hi):
        raise ValueError(
            f"box {lo.tolist()}..{hi.tolist()} is not 0 <= lo <= hi <= {resolution} on every axis"
        )
    return lo, hi


class DagQueries:
    """Queries of a DAG of a ``2^depth`` grid on its payload words.

    Subclasses set, in their constructor: ``_src`` (the words), ``_lay`` (the levels),
    ``_header``, ``_levels``, ``_grid``, ``_stream`` (the parsed colour stream or None),
    ``_compiled`` (whether the words are a scanned array the compiled code may read)
    and implement :meth:`_color_tables`.
    """

    _src: wq.Words
    _lay: wq.Layout
    _header: dict[str, Any]
    _levels: list[LevelInfo]
    _grid: Grid
    _stream: ColorStream | None
    _compiled: bool

    # ------------------------------------------------------------------ properties

    @property
    def depth(self) -> int:
        """``D``: the grid is ``2^D`` voxels on a side."""
        return self._lay.depth

    @property
    def resolution(self) -> int:
        """Voxels on a side, ``2^depth``."""
        return 1 << self._lay.depth

    @property
    def voxels(self) -> int:
        """Number of set voxels (the header's count)."""
        return int(self._header["voxels"])

    @property
    def grid(self) -> Grid:
        """The grid's placement in mesh coordinates (origin, voxel size)."""
        return self._grid

    @property
    def levels(self) -> list[LevelInfo]:
        """Per level, root first, leaves last: ``nodes`` in payload words ``offset`` + ``words``."""
        return list(self._levels)

    @property
    def header(self) -> dict[str, Any]:
        """The file's JSON header (a copy), including keys the reader does not know."""
        return dict(self._header)

    @property
    def version(self) -> int:
        """The file's format version: 1, or 2 (with sections, e.g. colours)."""
        return int(self._header["version"])

    @property
    def has_colors(self) -> bool:
        """Whether the file holds a colour for every set voxel."""
        return self._stream is not None or self._header.get("colors") is not None

    # ------------------------------------------------------------------ points

    def _locate(self, v: NDArray[np.int64]) -> NDArray[np.int64]:
        return wq.locate(self._src, self._lay, v)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether each point lies in a set voxel.

        Args:
            points: (n, 3) float, mesh coordinates (any leading shape ``(..., 3)``).

        Returns:
            (n,) bool (shape ``points.shape[:-1]``); False outside the grid and for NaN.
        """
        p = _rays.as_points(points, "points")
        flat = self._grid.to_voxel(p.reshape(-1, 3))
        n = self.resolution
        inside = np.all((flat >= 0) & (flat < n), axis=1)
        result = np.zeros(flat.shape[0], dtype=bool)
        v = np.floor(flat[inside]).astype(np.int64)
        if self._compiled and _fast.available():
            assert isinstance(self._src, wq.ArrayWords)
            result[inside] = _fast.locate(self._src.array, self.depth, v) < 0
        else:
            result[inside] = self._locate(v) < 0
        return result.reshape(p.shape[:-1])

    # ------------------------------------------------------------------ rays

    @overload
    def raycast(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: float = ...,
        *,
        colors: Literal[False] = ...,
    ) -> Hits: ...

    @overload
    def raycast(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: float = ...,
        *,
        colors: Literal[True],
    ) -> ColoredHits: ...

    @overload
    def raycast(
        self, origins: ArrayLike, directions: ArrayLike, t_max: float = ..., *, colors: bool
    ) -> Hits | ColoredHits: ...

    def raycast(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: float = np.inf,
        *,
        colors: bool = False,
    ) -> Hits | ColoredHits:
        """First set voxel along each ray, and with ``colors=True`` its colour.

        Hierarchical DDA over the DAG: each step descends a ray to the largest empty
        cube (or set voxel) holding its current voxel, then moves it, by ray/box slabs,
        past that cube. Vectorized over rays with numpy, or (a local DAG, numba
        installed: :mod:`svdag._fast`) compiled ray by ray; both give the same answers.

        Args:
            origins: (n, 3) float, ray origins in mesh coordinates.
            directions: (n, 3) float, ray directions in mesh units (need not be unit
                length; zero components are allowed). Origins and directions broadcast
                against each other (e.g. one origin, many directions).
            t_max: hits farther than ``t_max`` (in units of ``directions``) are misses.
            colors: also return each hit voxel's colour (the DAG must have colours).

        Returns:
            t: (n,) float64, the ray parameter where the ray enters the hit voxel
                (hit point ``origin + t * direction``); ``inf`` for a miss; 0 when the
                origin lies in a set voxel.
            voxel: (n, 3) int64, the hit voxel's indices; -1 for a miss.
            color: with ``colors=True`` only, (n, 3) uint8, :meth:`colors` of the hit
                voxel; 0 for a miss.

        Raises:
            ValueError: ``colors=True`` and the DAG has no colours; bad array shapes.
        """
        if colors:
            self._color_source()
        t, v = self._raycast(origins, directions, t_max, compiled=None)
        if not colors:
            return t, v
        color = np.zeros(v.shape, dtype=np.uint8)
        hit = v[..., 0] >= 0
        color[hit] = self.colors(v[hit])
        return t, v, color

    def _raycast(
        self, origins: ArrayLike, directions: ArrayLike, t_max: float, *, compiled: bool | None
    ) -> Hits:
        """:meth:`raycast` without colours; ``compiled``: force the walk (None: the
        compiled one where it can run)."""
        use = self._compiled and _fast.available() if compiled is None else compiled
        if not use:
            e = _rays.entries(self._grid, self.resolution, origins, directions, t_max)
            return _rays.cast(self._locate, self.resolution, e, t_max)
        assert isinstance(self._src, wq.ArrayWords)
        shape, o, d = _rays.flat_rays(origins, directions)
        origin = np.asarray(self._grid.origin, dtype=np.float64)
        g = self._grid.voxel_size
        t, v = _fast.cast(self._src.array, self.depth, o, d, origin, g, t_max)
        return t.reshape(shape), v.reshape(*shape, 3)

    # ------------------------------------------------------------------ enumeration

    def iter_voxels(self, chunk_size: int = 1 << 20) -> Iterator[NDArray[np.int64]]:
        """The set voxels, in chunks; works for any grid size.

        A depth-first walk with a bounded frontier per level: memory is
        ``O(depth chunk_size)``, whatever the grid.

        Args:
            chunk_size: at most this many voxels per chunk (at least 64 is used).

        Yields:
            (k, 3) int64 voxel indices ``(i, j, k)``, each set voxel exactly once over all
            chunks, in depth-first octree order (not sorted).
        """
        for corner, mask in wq.leaf_chunks(self._src, self._lay, max(1, chunk_size // 64)):
            bits = ((mask[:, None] >> _BIT64) & np.uint64(1)).astype(bool)
            leaf, bit = np.nonzero(bits)
            yield corner[leaf] + wq.LEAF_LOCAL[bit]

    def to_dense(self, box: BoxLike | None = None) -> NDArray[np.bool_]:
        """The grid, or a box of it, as a dense array.

        Args:
            box: ``[[i0, j0, k0], [i1, j1, k1]]``, the voxels ``i0 <= i < i1``, ... (each
                corner inside the grid); None: the whole grid. Only the nodes that meet
                the box are read.

        Returns:
            (N, N, N) bool with ``N = resolution`` (a box: ``(i1 - i0, j1 - j0, k1 - k0)``,
            element ``[0, 0, 0]`` voxel ``(i0, j0, k0)``), indexed ``[x, y, z]``.

        Raises:
            ValueError: the grid is larger than 512^3, or the box holds more than 512^3
                voxels (use :meth:`iter_voxels`); a bad box.
        """
        n = self.resolution
        if box is None:
            if n > MAX_DENSE_RESOLUTION:
                raise ValueError(
                    f"a {n}^3 grid is too large for to_dense() (at most "
                    f"{MAX_DENSE_RESOLUTION}^3); use to_dense(box=...) or iter_voxels()"
                )
            lo, hi = np.zeros(3, np.int64), np.full(3, n, np.int64)
        else:
            lo, hi = as_box(box, n)
            if int(np.prod(hi - lo)) > MAX_DENSE_RESOLUTION**3:
                raise ValueError(
                    f"a box of {'x'.join(map(str, (hi - lo).tolist()))} voxels is too large "
                    f"for to_dense() (at most {MAX_DENSE_RESOLUTION}^3 voxels); use "
                    "iter_voxels()"
                )
        return self._dense(lo, hi)

    def _dense(self, lo: NDArray[np.int64], hi: NDArray[np.int64]) -> NDArray[np.bool_]:
        lo4, hi4 = lo & ~3, (hi + 3) & ~3
        q = (hi4 - lo4) // 4
        dense = np.zeros(tuple((hi4 - lo4).tolist()), dtype=bool)
        if np.any(hi <= lo):
            return dense[: hi[0] - lo[0], : hi[1] - lo[1], : hi[2] - lo[2]].copy()
        blocks = dense.reshape(q[0], 4, q[1], 4, q[2], 4).transpose(0, 2, 4, 1, 3, 5)
        for corner, mask in wq.leaf_chunks(self._src, self._lay, 1 << 16, (lo, hi)):
            bits = ((mask[:, None] >> _BIT64) & np.uint64(1)).astype(bool)
            # bit x + 4 y + 16 z: reshaped row-major that is [z, y, x]
            cubes = bits.reshape(-1, 4, 4, 4).transpose(0, 3, 2, 1)
            c = (corner - lo4) // 4
            blocks[c[:, 0], c[:, 1], c[:, 2]] = cubes
        a, b = lo - lo4, hi - lo4
        if np.all(a == 0) and np.all(b == hi4 - lo4):
            return dense
        return dense[a[0] : b[0], a[1] : b[1], a[2] : b[2]].copy()

    def voxel_count(self, box: BoxLike | None = None) -> int:
        """Set voxels in a box of the grid (default: the whole grid, :attr:`voxels`).

        Args:
            box: ``[[i0, j0, k0], [i1, j1, k1]]`` as for :meth:`to_dense` (any size).

        A box is counted through the DAG: the nodes its faces cut are followed down to
        their leaves, and each subtree wholly inside is counted once per level however
        many paths reach it (:func:`svdag._words.count_in_box`).
        """
        if box is None:
            return self.voxels
        lo, hi = as_box(box, self.resolution)
        if np.any(hi <= lo):
            return 0
        return wq.count_in_box(self._src, self._lay, (lo, hi))

    # ------------------------------------------------------------------ colours

    def _color_source(self) -> ColorStream:
        stream = self._color_stream()
        if stream is None:
            raise ValueError("this DAG has no colours (a file written without a colour stream)")
        return stream

    def _color_stream(self) -> ColorStream | None:
        """The parsed colour stream (None without colours)."""
        return self._stream

    def _color_tables(
        self,
    ) -> tuple[list[wq.LevelStarts], list[NDArray[np.unsignedinteger[Any]]]]:
        """Every level's node starts and the interior levels' subtree counts."""
        raise NotImplementedError

    def colors(self, voxels: ArrayLike) -> NDArray[np.uint8]:
        """The colour of each voxel.

        Args:
            voxels: (n, 3) integer voxel indices ``(i, j, k)`` (any leading shape
                ``(..., 3)``), each set.

        Returns:
            (n, 3) uint8 sRGB (shape ``voxels.shape``), within the stream's ``max_error``
            of the colour the builder sampled on every channel.

        Raises:
            ValueError: the DAG has no colours; ``voxels`` is not integer ``(n, 3)``; a
                voxel is outside the grid or not set (the first such is named).
        """
        stream = self._color_source()
        v = as_voxels(voxels, self.resolution)
        flat = v.reshape(-1, 3)
        starts, counts = self._color_tables()
        index = wq.color_index(self._src, self._lay, starts, counts, flat)
        unset = np.flatnonzero(index < 0)
        if unset.size:
            i, j, k = flat[unset[0]].tolist()
            raise ValueError(f"voxel ({i}, {j}, {k}) is not set")
        return stream.colors_at(index).reshape(v.shape)
