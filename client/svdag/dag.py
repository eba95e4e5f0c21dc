"""A sparse voxel DAG read from a ``.svdag`` file, and the queries it answers.

:class:`DAG` holds the validated nodes of one file (``docs/format.md``) and
answers point membership, ray casts and voxel enumeration with numpy, vectorized
over the queries: every step processes all pending points or rays as arrays.

Coordinates: *mesh coordinates* are those of the uploaded mesh; voxel
``(i, j, k)`` is the box ``origin + s * (i, j, k) .. origin + s * (i + 1, j + 1, k + 1)``
with ``s = voxel_size`` (see :class:`Grid`). A point on a face shared by two
voxels belongs to the upper one (boxes are half-open, ``[lo, hi)``).

A version 2 file may hold one 8-bit sRGB colour per set voxel (:attr:`DAG.has_colors`):
:meth:`DAG.colors` reads the colours of voxels and ``DAG.raycast(..., colors=True)``
those of the hit voxels, through the voxels' depth-first indices
(:mod:`svdag.voxel_order`) and the compressed stream (:mod:`svdag.colors`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal, NamedTuple, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

import svdag.format as fmt
from svdag.colors import ColorStream
from svdag.exceptions import FormatError
from svdag.grid import Grid
from svdag.voxel_order import depth_first_index, sibling_prefix

__all__ = ["DAG", "Grid"]

MAX_DENSE_RESOLUTION = 512

# Leaf bit of local voxel (x, y, z) is x + 4 y + 16 z; _SUBBLOCK[b] selects the eight
# bits of the 2x2x2 sub-block b = bx | by << 1 | bz << 2 of a 4x4x4 leaf.
_SUBBLOCK = np.array(
    [
        sum(
            1 << ((2 * bx + x) + 4 * (2 * by + y) + 16 * (2 * bz + z))
            for x in (0, 1)
            for y in (0, 1)
            for z in (0, 1)
        )
        for b in range(8)
        for bx, by, bz in [(b & 1, (b >> 1) & 1, (b >> 2) & 1)]
    ],
    dtype=np.uint64,
)
_BIT64 = np.arange(64, dtype=np.uint64)
_OCTANT = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)
_LEAF_LOCAL = np.array([[b & 3, (b >> 2) & 3, (b >> 4) & 3] for b in range(64)], dtype=np.int64)

PathOrBytes = str | os.PathLike[str] | bytes | bytearray | memoryview
Hits = tuple[NDArray[np.float64], NDArray[np.int64]]
ColoredHits = tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.uint8]]


class _Level(NamedTuple):
    masks: NDArray[np.uint8]  # (n,) child masks
    first: NDArray[np.int64]  # (n + 1,) children[first[i]:first[i+1]] are node i's
    children: NDArray[np.uint32]  # (sum popcount,) indices into the next level


def _as_points(a: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), not {arr.shape}")
    return arr


def _as_voxels(a: ArrayLike, resolution: int) -> NDArray[np.int64]:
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


class DAG:
    """A minimal sparse voxel DAG of a ``2^depth`` grid, from a ``.svdag`` file.

    Build one with :meth:`load` (a path or the file's bytes) or :meth:`from_nodes`;
    ``DAG(data)`` is ``DAG.load(data)`` for bytes. The file's bytes are kept as they
    are, so :meth:`save` writes them back unchanged.

    Raises:
        FormatError: the bytes are not a valid ``.svdag`` file; the message says why.
    """

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        # bytes are immutable: kept as they are; anything else is copied once.
        raw = data if isinstance(data, bytes) else bytes(memoryview(data).cast("B"))
        file = fmt.decode(raw)
        nodes = fmt.to_nodes(file)
        if not fmt.is_minimal(nodes):
            raise FormatError("the DAG is not minimal: one level holds two equal nodes")
        self._data = raw
        self._file = file
        self._nodes = nodes
        self._grid = Grid.from_header(file.header)
        self._levels = [
            _Level(lvl.masks, lvl.first_child(), lvl.children)  # uint32: half the memory
            for lvl in nodes.interior
        ]
        self._stats: dict[str, Any] | None = None
        self._stream: ColorStream | None = file.color_stream()
        self._prefixes: list[NDArray[np.uint64]] | None = None

    # ------------------------------------------------------------------ construction

    @classmethod
    def load(cls, source: PathOrBytes) -> DAG:
        """Read and validate a ``.svdag`` file.

        Args:
            source: a file path, or the file's bytes.

        Raises:
            FormatError: bad magic, header, crc or node structure (the message says which).
            OSError: the path cannot be read.
        """
        if isinstance(source, bytes | bytearray | memoryview):
            return cls(source)
        return cls(Path(source).read_bytes())

    @classmethod
    def from_nodes(
        cls,
        nodes: fmt.DagNodes,
        *,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        voxel_size: float = 1.0,
        extra: Mapping[str, Any] | None = None,
        colors: bytes | None = None,
    ) -> DAG:
        """A DAG of in-memory nodes (encoded to a file and validated like one that was read).

        Args:
            nodes: a minimal DAG.
            origin: mesh coordinates of the grid's minimum corner.
            voxel_size: voxel edge in mesh units.
            extra: more header keys (see :func:`svdag.format.encode`).
            colors: the SVCC colour stream of its voxels in depth-first order
                (:func:`svdag.colors.encode`): a version 2 file. None: version 1.
        """
        data = fmt.encode(
            nodes,
            voxels=nodes.voxel_count(),
            origin=origin,
            voxel_size=voxel_size,
            extra=extra,
            colors=colors,
        )
        return cls(data)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the ``.svdag`` file (the exact bytes it was read from)."""
        target = Path(path)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        tmp.write_bytes(self._data)
        os.replace(tmp, target)

    def to_bytes(self) -> bytes:
        """The ``.svdag`` file's bytes."""
        return self._data

    # ------------------------------------------------------------------ properties

    @property
    def depth(self) -> int:
        """``D``: the grid is ``2^D`` voxels on a side."""
        return self._nodes.depth

    @property
    def resolution(self) -> int:
        """Voxels on a side, ``2^depth``."""
        return 1 << self._nodes.depth

    @property
    def voxels(self) -> int:
        """Number of set voxels."""
        return int(self._file.header["voxels"])

    @property
    def grid(self) -> Grid:
        """The grid's placement in mesh coordinates (origin, voxel size)."""
        return self._grid

    @property
    def levels(self) -> list[fmt.LevelInfo]:
        """Per level, root first, leaves last: ``nodes`` in payload words ``offset`` + ``words``."""
        return list(self._file.levels)

    @property
    def header(self) -> dict[str, Any]:
        """The file's JSON header (a copy), including keys the reader does not know."""
        return dict(self._file.header)

    @property
    def nodes(self) -> fmt.DagNodes:
        """The nodes as arrays (:class:`svdag.format.DagNodes`); do not modify them."""
        return self._nodes

    @property
    def version(self) -> int:
        """The file's format version: 1, or 2 (with sections, e.g. colours)."""
        return self._file.version

    @property
    def has_colors(self) -> bool:
        """Whether the file holds a colour for every set voxel."""
        return self._stream is not None

    @property
    def color_stream(self) -> bytes | None:
        """The SVCC colour stream as stored (:mod:`svdag.colors`), or None."""
        return self._file.colors

    @property
    def nbytes(self) -> int:
        """Size of the DAG: ``4 W`` bytes of payload (docs/format.md, size accounting)."""
        return 4 * int(self._file.words.shape[0])

    @property
    def stats(self) -> dict[str, Any]:
        """Statistics of the DAG, the keys the service's builder writes.

        Computed from the nodes: ``depth``, ``resolution``, ``voxels``, ``grid``
        (``origin``, ``voxel_size``), ``levels`` (per level, root first: ``level``,
        ``svo_nodes``, ``dag_nodes``), ``svo_nodes`` and ``dag_nodes`` (totals; the SVO is
        the octree the DAG reduces), ``svo_bytes`` and ``dag_bytes`` (docs/format.md
        size accounting), ``reduction`` (``svo_nodes / dag_nodes``) and ``bits_per_voxel``
        (``8 dag_bytes / voxels``). With colours, ``colors``: ``count`` (colours),
        ``bytes`` (the stream's length), ``bits_per_voxel`` (``8 bytes / count``),
        ``max_error`` (the bound every channel keeps, 0: lossless) and ``blocks``. Other
        members of the header's ``"stats"`` object, if the file has one (the builder's
        ``triangles``), are kept.
        """
        if self._stats is None:
            dag_nodes = self._nodes.level_nodes()
            svo_nodes = self._nodes.svo_level_nodes()
            svo_total, dag_total = sum(svo_nodes), sum(dag_nodes)
            computed: dict[str, Any] = {
                "depth": self.depth,
                "resolution": self.resolution,
                "voxels": self.voxels,
                "grid": self._grid.to_json(),
                "levels": [
                    {"level": i, "svo_nodes": s, "dag_nodes": d}
                    for i, (s, d) in enumerate(zip(svo_nodes, dag_nodes, strict=True))
                ],
                "svo_nodes": svo_total,
                "dag_nodes": dag_total,
                "svo_bytes": self._nodes.svo_bytes(),
                "dag_bytes": self.nbytes,
                "reduction": svo_total / dag_total if dag_total else 0.0,
                "bits_per_voxel": 8.0 * self.nbytes / self.voxels if self.voxels else 0.0,
            }
            written = self._file.header.get("stats")
            old = written if isinstance(written, dict) else {}
            if self._stream is not None:
                old_colors = old.get("colors")
                computed["colors"] = {
                    **(old_colors if isinstance(old_colors, dict) else {}),
                    **self._color_stats(self._stream),
                }
            self._stats = {**old, **computed}
        return copy.deepcopy(self._stats)

    def _color_stats(self, stream: ColorStream) -> dict[str, Any]:
        size = len(self._file.colors or b"")
        return {
            "count": stream.count,
            "bytes": size,
            "bits_per_voxel": 8.0 * size / stream.count if stream.count else 0.0,
            "max_error": stream.max_error,
            "blocks": stream.blocks,
        }

    def __repr__(self) -> str:
        colors = " colors" if self.has_colors else ""
        return (
            f"<DAG depth={self.depth} voxels={self.voxels} "
            f"nodes={sum(self._nodes.level_nodes())} nbytes={self.nbytes}{colors}>"
        )

    # ------------------------------------------------------------------ colours

    def _color_source(self) -> ColorStream:
        if self._stream is None:
            raise ValueError("this DAG has no colours (a file written without a colour stream)")
        return self._stream

    def _sibling_prefixes(self) -> list[NDArray[np.uint64]]:
        """Per interior level, per child pointer, the voxels of the siblings before it
        (computed once: one uint64 a pointer)."""
        if self._prefixes is None:
            counts = self._file.counts
            assert counts is not None  # a file with colours has counts (docs/format.md)
            self._prefixes = [
                sibling_prefix(lvl, counts[i + 1]) for i, lvl in enumerate(self._nodes.interior)
            ]
        return self._prefixes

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
        v = _as_voxels(voxels, self.resolution)
        flat = v.reshape(-1, 3)
        index = depth_first_index(self._nodes, flat, self._sibling_prefixes())
        unset = np.flatnonzero(index < 0)
        if unset.size:
            i, j, k = flat[unset[0]].tolist()
            raise ValueError(f"voxel ({i}, {j}, {k}) is not set")
        return stream.colors_at(index).reshape(v.shape)

    # ------------------------------------------------------------------ point queries

    def _locate(self, v: NDArray[np.int64]) -> NDArray[np.int64]:
        """Descend from the root to each voxel.

        Args:
            v: (m, 3) int64 voxel indices, each in ``0 .. resolution - 1``.

        Returns:
            (m,) int64: -1 where the voxel is set; else ``k`` such that the voxel lies in
            an empty, aligned cube of ``2^k`` voxels on a side (the largest the DAG shows).
        """
        depth = self.depth
        out = np.full(v.shape[0], -1, dtype=np.int64)
        idx = np.arange(v.shape[0])
        node = np.zeros(v.shape[0], dtype=np.int64)
        for li, lvl in enumerate(self._levels):
            shift = depth - 1 - li
            b = (v[idx] >> shift) & 1
            octant = b[:, 0] | (b[:, 1] << 1) | (b[:, 2] << 2)
            mask = lvl.masks[node].astype(np.int64)
            has = ((mask >> octant) & 1).astype(bool)
            out[idx[~has]] = shift
            idx, node, mask, octant = idx[has], node[has], mask[has], octant[has]
            rank = fmt.popcount8(mask & ((1 << octant) - 1)).astype(np.int64)
            node = lvl.children[lvl.first[node] + rank]
        leaf = self._nodes.leaves[node]
        local = v[idx] & 3
        bit = (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
        is_set = ((leaf >> bit) & np.uint64(1)).astype(bool)
        sub = (local[:, 0] >> 1) | ((local[:, 1] >> 1) << 1) | ((local[:, 2] >> 1) << 2)
        sub_empty = (leaf & _SUBBLOCK[sub]) == 0
        out[idx] = np.where(is_set, -1, np.where(sub_empty, 1, 0))
        return out

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether each point lies in a set voxel.

        Args:
            points: (n, 3) float, mesh coordinates (any leading shape ``(..., 3)``).

        Returns:
            (n,) bool (shape ``points.shape[:-1]``); False outside the grid and for NaN.
        """
        p = _as_points(points, "points")
        flat = self._grid.to_voxel(p.reshape(-1, 3))
        n = self.resolution
        inside = np.all((flat >= 0) & (flat < n), axis=1)
        result = np.zeros(flat.shape[0], dtype=bool)
        v = np.floor(flat[inside]).astype(np.int64)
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

        Hierarchical DDA over the DAG, vectorized over rays: each step descends all
        pending rays from the root to the largest empty cube (or set voxel) holding
        their current voxel, then moves them, by ray/box slabs, past that cube.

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
        t, v = self._raycast(origins, directions, t_max)
        if not colors:
            return t, v
        color = np.zeros(v.shape, dtype=np.uint8)
        hit = v[..., 0] >= 0
        color[hit] = self.colors(v[hit])
        return t, v, color

    def _raycast(self, origins: ArrayLike, directions: ArrayLike, t_max: float) -> Hits:
        """:meth:`raycast` without colours."""
        o_mesh, d_mesh = np.broadcast_arrays(
            _as_points(origins, "origins"), _as_points(directions, "directions")
        )
        shape = o_mesh.shape[:-1]
        o = self._grid.to_voxel(o_mesh.reshape(-1, 3))
        d = d_mesh.reshape(-1, 3) / self._grid.voxel_size
        t_out = np.full(o.shape[0], np.inf)
        v_out = np.full((o.shape[0], 3), -1, dtype=np.int64)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            idx, t, v = self._entries(o, d, t_max)
            o, d = o[idx], d[idx]
            while idx.size:
                ls = self._locate(v)
                hit = ls < 0
                t_out[idx[hit]] = t[hit]
                v_out[idx[hit]] = v[hit]
                miss = ~hit
                idx, o, d, t, v, ls = idx[miss], o[miss], d[miss], t[miss], v[miss], ls[miss]
                t, w = self._leave_cube(o, d, t, v, ls)
                going = np.isfinite(t) & (t <= t_max) & np.all((w >= 0) & (w < self.resolution), 1)
                idx, o, d, t, v = idx[going], o[going], d[going], t[going], w[going]
        return t_out.reshape(shape), v_out.reshape(*shape, 3)

    def _entries(
        self, o: NDArray[np.float64], d: NDArray[np.float64], t_max: float
    ) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.int64]]:
        """Where rays (grid coordinates, (n, 3) each) enter the grid: the indices of those
        that do within ``t_max``, their entry ``t`` and the voxel they enter."""
        n = float(self.resolution)
        inside = (o >= 0) & (o < n)
        t_lo = np.where(d > 0, -o / d, np.where(d < 0, (n - o) / d, -np.inf))
        t_hi = np.where(d > 0, (n - o) / d, np.where(d < 0, -o / d, np.inf))
        t_lo = np.where((d == 0) & ~inside, np.inf, t_lo)
        t_enter = np.maximum(t_lo.max(axis=1), 0.0)
        ok = np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1)
        ok &= (t_enter < t_hi.min(axis=1)) & (t_enter <= t_max)
        idx = np.flatnonzero(ok)
        t = t_enter[idx]
        p = np.where(d[idx] == 0, o[idx], o[idx] + t[:, None] * d[idx])
        return idx, t, np.clip(np.floor(p), 0, n - 1).astype(np.int64)

    @staticmethod
    def _leave_cube(
        o: NDArray[np.float64],
        d: NDArray[np.float64],
        t: NDArray[np.float64],
        v: NDArray[np.int64],
        ls: NDArray[np.int64],
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Move rays past the empty cube of side ``2^ls`` holding voxel ``v``, through its
        exit face: the new ``t`` and the voxel beyond (which may be outside the grid)."""
        side = (1 << ls)[:, None]
        lo = (v >> ls[:, None]) << ls[:, None]
        t_face = np.where(d > 0, (lo + side - o) / d, np.where(d < 0, (lo - o) / d, np.inf))
        axis = np.argmin(t_face, axis=1)
        rows = np.arange(o.shape[0])
        t_next = t_face[rows, axis]
        p = np.where(d == 0, o, o + t_next[:, None] * d)
        w = np.clip(np.floor(p), lo, lo + side - 1).astype(np.int64)
        # Never step back along an axis (rounding near a face could).
        w = np.where(d > 0, np.maximum(w, v), np.where(d < 0, np.minimum(w, v), v))
        step_lo = d[rows, axis] < 0
        w[rows, axis] = np.where(step_lo, lo[rows, axis] - 1, lo[rows, axis] + side[:, 0])
        return np.maximum(t, t_next), w

    # ------------------------------------------------------------------ enumeration

    def _leaf_chunks(
        self, max_nodes: int
    ) -> Iterator[tuple[NDArray[np.int64], NDArray[np.uint64]]]:
        """The octree's leaves (no sharing), at most ``max_nodes`` at a time.

        Yields:
            corner: (k, 3) int64, each leaf's minimum voxel (multiples of 4).
            mask: (k,) uint64, its 4x4x4 mask (bit ``x + 4 y + 16 z``).
        """
        leaves = self._nodes.leaves
        leaf_level = self.depth - 2
        stack = [(0, np.zeros(1, dtype=np.int64), np.zeros((1, 3), dtype=np.int64))]
        while stack:
            li, node, pos = stack.pop()
            if node.shape[0] > max_nodes:
                stack.append((li, node[max_nodes:], pos[max_nodes:]))
                node, pos = node[:max_nodes], pos[:max_nodes]
            if li == leaf_level:
                masks = leaves[node]
                keep = masks != 0
                if np.any(keep):
                    yield 4 * pos[keep], masks[keep]
                continue
            lvl = self._levels[li]
            present = ((lvl.masks[node][:, None] >> np.arange(8)) & 1).astype(bool)
            owner, octant = np.nonzero(present)
            counts = present.sum(axis=1)
            rank = np.arange(owner.shape[0]) - (np.cumsum(counts) - counts)[owner]
            child = lvl.children[lvl.first[node][owner] + rank]
            stack.append((li + 1, child, 2 * pos[owner] + _OCTANT[octant]))

    def iter_voxels(self, chunk_size: int = 1 << 20) -> Iterator[NDArray[np.int64]]:
        """The set voxels, in chunks; works for any grid size.

        Args:
            chunk_size: at most this many voxels per chunk (at least 64 is used).

        Yields:
            (k, 3) int64 voxel indices ``(i, j, k)``, each set voxel exactly once over all
            chunks, in depth-first octree order (not sorted).
        """
        for corner, mask in self._leaf_chunks(max(1, chunk_size // 64)):
            bits = ((mask[:, None] >> _BIT64) & np.uint64(1)).astype(bool)
            leaf, bit = np.nonzero(bits)
            yield corner[leaf] + _LEAF_LOCAL[bit]

    def to_dense(self) -> NDArray[np.bool_]:
        """The grid as a dense array.

        Returns:
            (N, N, N) bool with ``N = resolution``, indexed ``[x, y, z]``.

        Raises:
            ValueError: the grid is larger than 512^3 (use :meth:`iter_voxels`).
        """
        n = self.resolution
        if n > MAX_DENSE_RESOLUTION:
            raise ValueError(
                f"a {n}^3 grid is too large for to_dense() (at most "
                f"{MAX_DENSE_RESOLUTION}^3); use iter_voxels()"
            )
        dense = np.zeros((n, n, n), dtype=bool)
        q = n // 4
        blocks = dense.reshape(q, 4, q, 4, q, 4).transpose(0, 2, 4, 1, 3, 5)
        for corner, mask in self._leaf_chunks(1 << 16):
            bits = ((mask[:, None] >> _BIT64) & np.uint64(1)).astype(bool)
            # bit x + 4 y + 16 z: reshaped row-major that is [z, y, x]
            cubes = bits.reshape(-1, 4, 4, 4).transpose(0, 3, 2, 1)
            c = corner // 4
            blocks[c[:, 0], c[:, 1], c[:, 2]] = cubes
        return dense
