"""binvox: Patrick Min's dense, run-length encoded voxel file (``.binvox``).

Layout: an ASCII header, then the voxels as run-length pairs::

    #binvox 1
    dim N N N
    translate tx ty tz
    scale S
    data
    (value u8, count u8) pairs, count 1..255, covering the N^3 voxels

The voxels are in binvox's order: ``index = x N^2 + z N + y`` (y fastest, then z,
then x). ``translate`` is the grid's minimum corner and ``scale`` its side (``N`` voxel
sizes), in mesh units, so voxel ``(i, j, k)`` is the box ``translate + scale (i, j, k)
/ N`` to ``translate + scale (i + 1, j + 1, k + 1) / N``.

Dense by definition, so bounded: at most :data:`MAX_RESOLUTION` a side. It is written in
slabs of a few x values (at most 16 Mi voxels each, filled from the DAG's leaves and full
subtrees in that x range), so no array of the whole grid is ever made; runs carry over
from one slab to the next.

May import: numpy, :mod:`svdag.dag` and this package's modules.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from svdag.dag import DAG
from svdag.export._output import ExportTooLarge, Output, Sink, open_output
from svdag.export.walk import Piece, leaf_prefix, walk

__all__ = ["MAX_RESOLUTION", "binvox_bytes_bound", "check_resolution", "export_binvox"]

MAX_RESOLUTION = 1024
"""The largest grid side binvox exports: 1024^3 voxels (depth 10)."""
SLAB_VOXELS = 1 << 24
_LOCAL = np.array([[b & 3, (b >> 2) & 3, (b >> 4) & 3] for b in range(64)], dtype=np.int64)
_RUN = 255


def check_resolution(dag: DAG) -> None:
    """Raises :class:`~svdag.export.ExportTooLarge` above :data:`MAX_RESOLUTION`."""
    if dag.resolution > MAX_RESOLUTION:
        raise ExportTooLarge(
            f"binvox is dense: a {dag.resolution}^3 grid (depth {dag.depth}) is above the "
            f"largest it exports, {MAX_RESOLUTION}^3 (depth 10); export vdb or hashdag instead"
        )


def _header(dag: DAG) -> bytes:
    n = dag.resolution
    origin = [repr(float(c)) for c in dag.grid.origin]
    side = repr(float(dag.grid.voxel_size * n))
    return (
        f"#binvox 1\ndim {n} {n} {n}\ntranslate {' '.join(origin)}\nscale {side}\ndata\n".encode()
    )


def binvox_bytes_bound(dag: DAG) -> int:
    """An upper bound of :func:`export_binvox`'s size: its header and two bytes a run,
    where runs of set voxels are at most ``voxels``, runs of empty ones one more, and a
    run longer than 255 is split."""
    n = dag.resolution
    runs = 2 * dag.voxels + 1 + -(-(n**3) // _RUN)
    return len(_header(dag)) + 2 * runs


class _Runs:
    """Run-length pairs of a stream of bools given in pieces; the last run is held back
    until the next piece shows whether it goes on."""

    def __init__(self, sink: Sink) -> None:
        self.sink = sink
        self.value = False
        self.length = 0

    def add(self, flat: NDArray[np.bool_]) -> None:
        if flat.size == 0:
            return
        cuts = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        bounds = np.concatenate([[0], cuts, [flat.size]])
        values = flat[bounds[:-1]]
        lengths = np.diff(bounds)
        if self.length and bool(values[0]) == self.value:
            lengths[0] += self.length
        elif self.length:
            values = np.concatenate([[self.value], values])
            lengths = np.concatenate([[self.length], lengths])
        self._emit(values[:-1], lengths[:-1])
        self.value, self.length = bool(values[-1]), int(lengths[-1])

    def close(self) -> None:
        if self.length:
            self._emit(np.array([self.value]), np.array([self.length]))
            self.length = 0

    def _emit(self, values: NDArray[np.bool_], lengths: NDArray[np.int64]) -> None:
        if values.size == 0:
            return
        pairs = -(-lengths // _RUN)
        counts = np.full(int(pairs.sum()), _RUN, dtype=np.int64)
        counts[np.cumsum(pairs) - 1] = lengths - _RUN * (pairs - 1)
        out = np.empty(2 * counts.size, dtype=np.uint8)
        out[0::2] = np.repeat(values, pairs)
        out[1::2] = counts
        self.sink.write(out.tobytes())


def _fill(slab: NDArray[np.bool_], x0: int, piece: Piece, dag: DAG) -> None:
    """Set ``piece``'s voxels in ``slab`` ((T, N, N) indexed ``[x - x0, z, y]``)."""
    if piece.full:
        side = 1 << (dag.depth - piece.level)
        thick = slab.shape[0]
        for x, y, z in piece.origin.tolist():
            a, b = max(x, x0) - x0, min(x + side, x0 + thick) - x0
            slab[a:b, z : z + side, y : y + side] = True
        return
    bits, _ = leaf_prefix(dag.nodes.leaves[piece.node])
    leaf, bit = np.nonzero(bits)
    v = piece.origin[leaf] + _LOCAL[bit]
    slab[v[:, 0] - x0, v[:, 2], v[:, 1]] = True


def export_binvox(dag: DAG, out: Output, *, limit: int | None = None) -> None:
    """Write ``dag`` as a ``.binvox`` file (module docstring).

    Args:
        dag: the DAG, at most :data:`MAX_RESOLUTION` a side.
        out: a path or a binary file.
        limit: most bytes to write.

    Raises:
        ExportTooLarge: the grid is larger than 1024^3, or the file than ``limit``.
    """
    check_resolution(dag)
    n = dag.resolution
    thick = max(1, min(n, SLAB_VOXELS // (n * n)))
    with open_output(out, limit) as sink:
        sink.write(_header(dag))
        runs = _Runs(sink)
        for x0 in range(0, n, thick):
            slab = np.zeros((thick, n, n), dtype=bool)
            for piece in walk(dag.nodes, tiles_from=3, x_range=(x0, x0 + thick)):
                _fill(slab, x0, piece, dag)
            runs.add(slab.reshape(-1))
        runs.close()
