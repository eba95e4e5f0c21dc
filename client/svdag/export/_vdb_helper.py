"""Builds a level set ``.vdb`` file with OpenVDB's Python module, from blocks sent on stdin.

Run by :mod:`svdag.export.vdb` with the Python that has OpenVDB's module (Debian's
``python3-openvdb`` is built for ``/usr/bin/python3``, with Debian's numpy), so this
script imports neither svdag nor anything but the standard library, numpy and the
module (``pyopenvdb``, or ``openvdb`` for the newer bindings). (The voxels' own grids
are written by svdag itself: :mod:`svdag.export.vdb_file`.)

``python3 _vdb_helper.py --probe`` prints the module's version and exits 0 when it
imports. ``python3 _vdb_helper.py OUT.vdb`` reads, on stdin, one JSON line (``name``,
``voxel_size``, ``translation``, ``level_set``: the band's half-width in voxels,
``metadata``), then records of a tag byte and a little-endian u64 length followed by
that many bytes:

- ``F``: u64 ``m``, int32 (m, 3) minimum voxels of 8^3 blocks and float32
  (m, 8, 8, 8) their values indexed [x][y][z], the background (``level_set`` voxel
  sizes) where inactive: a ``FloatGrid`` level set, its inactive signs flood-filled;
- ``E``: the end: the grid is written to OUT.vdb, one JSON line of counts goes to
  stdout, and the script exits 0.
"""

from __future__ import annotations

import itertools
import json
import struct
import sys
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

try:
    import pyopenvdb as vdb
except ImportError:
    import openvdb as vdb

RUN = 32  # blocks adjacent along z copied by one call (fewer calls, same voxels)


def runs(origins: NDArray[np.int64]) -> list[tuple[int, int]]:
    """Start/end index pairs of runs of blocks adjacent along z (origins sorted x, y, z)."""
    if origins.shape[0] == 0:
        return []
    same = (origins[1:, 0] == origins[:-1, 0]) & (origins[1:, 1] == origins[:-1, 1])
    breaks = ~(same & (origins[1:, 2] == origins[:-1, 2] + 8))
    starts = [0, *(np.flatnonzero(breaks) + 1).tolist(), origins.shape[0]]
    out: list[tuple[int, int]] = []
    for a, b in itertools.pairwise(starts):
        out.extend((s, min(s + RUN, b)) for s in range(a, b, RUN))
    return out


def copy_blocks(grid: Any, origins: NDArray[np.int64], dense: NDArray[Any]) -> None:
    """Copy (m, 8, 8, 8, ...) blocks into ``grid``, runs along z by one call each."""
    order = np.lexsort((origins[:, 2], origins[:, 1], origins[:, 0]))
    origins, dense = origins[order], dense[order]
    for a, b in runs(origins):
        run = dense[a:b]
        arr = np.concatenate(list(run), axis=2) if b - a > 1 else run[0]
        grid.copyFromArray(np.ascontiguousarray(arr), tuple(int(c) for c in origins[a]))


def read_exact(stream: BinaryIO, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise EOFError(f"input ended after {len(data)} of {n} bytes")
    return data


def make_grid(kind: Any, name: str, transform: Any) -> Any:
    grid = kind()
    grid.name = name
    grid.transform = transform
    return grid


def level_set(header: dict[str, Any], stream: BinaryIO, transform: Any) -> Any:
    """The level set of the ``F`` records' blocks."""
    background = float(header["level_set"]) * float(header["voxel_size"])
    grid = make_grid(lambda: vdb.FloatGrid(background), header["name"], transform)
    grid.gridClass = vdb.GridClass.LEVEL_SET
    while True:
        tag = read_exact(stream, 1)
        (length,) = struct.unpack("<Q", read_exact(stream, 8))
        payload = read_exact(stream, length)
        if tag == b"E":
            break
        (m,) = struct.unpack_from("<Q", payload)
        origins = np.frombuffer(payload, "<i4", 3 * m, 8).reshape(m, 3).astype(np.int64)
        values = np.frombuffer(payload, "<f4", m * 512, 8 + 12 * m).reshape(m, 8, 8, 8)
        copy_blocks(grid, origins, values)
    grid.signedFloodFill()
    return grid


def build(header: dict[str, Any], stream: BinaryIO) -> Any:
    matrix = [[header["voxel_size"] if i == j else 0.0 for j in range(4)] for i in range(3)]
    matrix.append([*header["translation"], 1.0])
    return level_set(header, stream, vdb.createLinearTransform(matrix))


def main(argv: list[str]) -> int:
    if argv[1:] == ["--probe"]:
        print(json.dumps({"openvdb": list(vdb.LIBRARY_VERSION), "module": vdb.__name__}))
        return 0
    stream = sys.stdin.buffer
    header = json.loads(stream.readline())
    grid = build(header, stream)
    grid.updateMetadata({str(k): v for k, v in header["metadata"].items()})
    vdb.write(argv[1], grids=[grid])
    print(json.dumps({"active_voxels": grid.activeVoxelCount(), "leaves": grid.leafCount()}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
