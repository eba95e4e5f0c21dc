"""Builds a ``.vdb`` file with OpenVDB's Python module, from blocks sent on stdin.

Run by :mod:`svdag.export.vdb` with the Python that has OpenVDB's module (Debian's
``python3-openvdb`` is built for ``/usr/bin/python3``, with Debian's numpy), so this
script imports neither svdag nor anything but the standard library, numpy and the
module (``pyopenvdb``, or ``openvdb`` for the newer bindings).

``python3 _vdb_helper.py --probe`` prints the module's version and exits 0 when it
imports. ``python3 _vdb_helper.py OUT.vdb`` reads, on stdin, one JSON line (``name``,
``voxel_size``, ``translation``, ``colors``, ``metadata``), then records of a tag byte
and a little-endian u64 length followed by that many bytes:

- ``T``: tiles, int32 (m, 4) rows ``x y z side``: every voxel of the cube is set;
- ``B``: blocks of 8^3 voxels, int32 (m, 3) minimum voxels, then uint64 (m, 8) the
  masks of their eight 4^3 leaves (leaf ``dx + 2 dy + 4 dz``, bit ``x + 4 y + 16 z``);
- ``C``: the same, then uint8 (m, 8, 64, 3) the sRGB colour of each voxel;
- ``F`` (with ``level_set``, the half-width in voxels, in the header, instead of the
  others): u64 ``m``, int32 (m, 3) minimum voxels of 8^3 blocks and float32
  (m, 8, 8, 8) their values indexed [x][y][z], the background (``level_set`` voxel
  sizes) where inactive: a ``FloatGrid`` level set, its inactive signs flood-filled;
- ``E``: the end: the grids are written to OUT.vdb, one JSON line of counts goes to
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


def block_arrays(leaves: NDArray[Any], extra: tuple[int, ...] = ()) -> NDArray[Any]:
    """(m, 8, 8, 8, *extra) arrays indexed [x][y][z] from (m, 8, 64, *extra) leaf data."""
    m = leaves.shape[0]
    # leaf index dz dy dx (c = dx + 2 dy + 4 dz), bit z y x (b = x + 4 y + 16 z)
    shaped = leaves.reshape((m, 2, 2, 2, 4, 4, 4, *extra))
    axes = (0, 3, 6, 2, 5, 1, 4, *(7 + i for i in range(len(extra))))
    return shaped.transpose(axes).reshape((m, 8, 8, 8, *extra))


def leaf_bits(masks: NDArray[np.uint64]) -> NDArray[np.bool_]:
    """(m, 8, 64) bool of (m, 8) uint64 leaf masks."""
    raw = np.ascontiguousarray(masks, dtype="<u8").view(np.uint8).reshape(masks.shape[0], 8, 8)
    return np.unpackbits(raw, axis=2, bitorder="little").astype(bool)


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


def add_tiles(grid: Any, rows: NDArray[np.int32]) -> None:
    for x, y, z, side in rows.tolist():
        grid.fill((x, y, z), (x + side - 1, y + side - 1, z + side - 1), True, True)


def add_colors(
    grid: Any, origins: NDArray[np.int64], bits: NDArray[np.bool_], colors: NDArray[np.uint8]
) -> None:
    """The colour grid's blocks; a black voxel (the background) is set on by hand."""
    rgb = block_arrays(colors.astype(np.float32) / 255.0, (3,))
    on = block_arrays(bits)
    rgb[~on] = 0.0
    copy_blocks(grid, origins, rgb)
    black = on & ~rgb.any(axis=-1)
    if black.any():
        access = grid.getAccessor()
        for i, x, y, z in np.argwhere(black).tolist():
            o = origins[i]
            access.setValueOn((int(o[0]) + x, int(o[1]) + y, int(o[2]) + z), (0.0, 0.0, 0.0))


def read_exact(stream: BinaryIO, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise EOFError(f"input ended after {len(data)} of {n} bytes")
    return data


def read_blocks(
    payload: bytes, with_colors: bool
) -> tuple[NDArray[np.int64], NDArray[np.uint64], NDArray[np.uint8] | None]:
    m = struct.unpack_from("<Q", payload)[0]
    at = 8
    origins = np.frombuffer(payload, "<i4", 3 * m, at).reshape(m, 3)
    at += 12 * m
    masks = np.frombuffer(payload, "<u8", 8 * m, at).reshape(m, 8)
    at += 64 * m
    colors = None
    if with_colors:
        colors = np.frombuffer(payload, np.uint8, m * 8 * 64 * 3, at).reshape(m, 8, 64, 3)
    return origins.astype(np.int64), masks, colors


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


def build(header: dict[str, Any], stream: BinaryIO) -> tuple[Any, Any]:
    matrix = [[header["voxel_size"] if i == j else 0.0 for j in range(4)] for i in range(3)]
    matrix.append([*header["translation"], 1.0])
    transform = vdb.createLinearTransform(matrix)
    if header.get("level_set"):
        return level_set(header, stream, transform), None
    voxels = make_grid(vdb.BoolGrid, header["name"], transform)
    colors = make_grid(vdb.Vec3SGrid, "color", transform) if header["colors"] else None
    while True:
        tag = read_exact(stream, 1)
        (length,) = struct.unpack("<Q", read_exact(stream, 8))
        payload = read_exact(stream, length)
        if tag == b"E":
            return voxels, colors
        if tag == b"T":
            add_tiles(voxels, np.frombuffer(payload, "<i4").reshape(-1, 4))
            continue
        origins, masks, rgb = read_blocks(payload, tag == b"C")
        bits = leaf_bits(masks)
        copy_blocks(voxels, origins, block_arrays(bits))
        if colors is not None and rgb is not None:
            add_colors(colors, origins, bits, rgb)


def main(argv: list[str]) -> int:
    if argv[1:] == ["--probe"]:
        print(json.dumps({"openvdb": list(vdb.LIBRARY_VERSION), "module": vdb.__name__}))
        return 0
    stream = sys.stdin.buffer
    header = json.loads(stream.readline())
    voxels, colors = build(header, stream)
    grids = [voxels] if colors is None else [voxels, colors]
    for g in grids:
        g.updateMetadata({str(k): v for k, v in header["metadata"].items()})
    vdb.write(argv[1], grids=grids)
    print(json.dumps({"active_voxels": voxels.activeVoxelCount(), "leaves": voxels.leafCount()}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
