"""Reads an uploaded ``.vdb`` file with OpenVDB's Python module and writes its active voxels.

Run by :mod:`svdag_service.builder.vdb_input` with the Python that has OpenVDB's module
(Debian's ``python3-openvdb`` is built for ``/usr/bin/python3``), under an address-space
limit, so this script imports nothing but the standard library, numpy and the module.

Its first argument is the address space it may use, bytes (set before the module is
imported). ``python3 _vdb_read_helper.py MEMORY inspect FILE`` reads the grids'
metadata alone (no voxel data) and prints one JSON line: the chosen grid's ``name``,
``type``, ``bbox_min``, ``bbox_max`` and ``voxels`` as the file declares them.

``python3 _vdb_read_helper.py MEMORY read FILE MAX_VOXELS MAX_SIDE`` reads the chosen grid and
prints one JSON line (``name``, ``type``, ``voxels``, ``bbox_min``, ``bbox_max``,
``voxel_size``, ``translation``), then, once the counted active voxels are at most
``MAX_VOXELS`` and their box at most ``MAX_SIDE`` a side, the voxels' index coordinates
as little-endian int32 ``(n, 3)`` rows (tiles expanded). A refusal is one JSON line
``{"error": "too_large" | "bad", "message": ...}`` and exit status 0.

The chosen grid is the one named ``density`` if the file has one, else its first grid.
"""

from __future__ import annotations

import importlib
import json
import resource
import sys
from typing import Any, BinaryIO

import numpy as np

vdb: Any = None

CHOSEN = "density"
_BATCH = 1 << 16


def choose(grids: list[Any]) -> Any:
    """The grid named :data:`CHOSEN`, else the first."""
    for grid in grids:
        if grid.name == CHOSEN:
            return grid
    return grids[0]


def refuse(kind: str, message: str) -> int:
    print(json.dumps({"error": kind, "message": message}), flush=True)
    return 0


def inspect(path: str) -> int:
    grids = vdb.readAllGridMetadata(path)
    if not grids:
        return refuse("bad", "the VDB file holds no grids")
    grid = choose(grids)
    meta = grid.metadata
    answer = {
        "name": grid.name,
        "type": grid.valueTypeName,
        "bbox_min": list(meta.get("file_bbox_min", (0, 0, 0))),
        "bbox_max": list(meta.get("file_bbox_max", (-1, -1, -1))),
        "voxels": int(meta.get("file_voxel_count", 0)),
    }
    print(json.dumps(answer), flush=True)
    return 0


def transform_of(grid: Any) -> tuple[float, list[float]] | str:
    """``(voxel size, world position of index 0)`` of a uniform axis-aligned linear
    transform, or why the transform is not one."""
    t = grid.transform
    if not t.isLinear:
        return "the grid's transform is not linear (a frustum)"
    origin = np.array(t.indexToWorld((0, 0, 0)), dtype=np.float64)
    axes = np.array([t.indexToWorld(a) for a in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]) - origin
    size = float(axes[0, 0])
    if not size > 0 or not np.allclose(axes, size * np.eye(3), rtol=1e-9, atol=0.0):
        return "the grid's transform is not a uniform scale and translation (rotated or stretched)"
    return size, origin.tolist()


def write_voxels(grid: Any, out: BinaryIO) -> None:
    """Every active voxel's index coordinates, in batches of int32 rows."""
    rows: list[tuple[int, int, int]] = []
    for item in grid.iterOnValues():
        lo, hi = item["min"], item["max"]
        if item["count"] == 1:
            rows.append(lo)
            if len(rows) >= _BATCH:
                out.write(np.asarray(rows, dtype="<i4").tobytes())
                rows = []
            continue
        x, y, z = np.mgrid[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
        out.write(np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype("<i4").tobytes())
    if rows:
        out.write(np.asarray(rows, dtype="<i4").tobytes())


def read(path: str, max_voxels: int, max_side: int) -> int:
    grids, _ = vdb.readAll(path)
    if not grids:
        return refuse("bad", "the VDB file holds no grids")
    grid = choose(grids)
    voxels = int(grid.activeVoxelCount())
    if voxels > max_voxels:
        return refuse(
            "too_large",
            f"the VDB grid {grid.name!r} has {voxels} active voxels; at most {max_voxels} "
            "are accepted (SVDAG_MAX_GRID_VOXELS)",
        )
    lo, hi = grid.evalActiveVoxelBoundingBox()
    side = max(h - low + 1 for low, h in zip(lo, hi, strict=True)) if voxels else 0
    if side > max_side:
        return refuse(
            "too_large",
            f"the VDB grid's active voxels span {side} voxels; at most {max_side} a side are "
            "accepted (SVDAG_MAX_DEPTH)",
        )
    transform = transform_of(grid)
    if isinstance(transform, str):
        return refuse("bad", transform)
    header = {
        "name": grid.name,
        "type": grid.valueTypeName,
        "voxels": voxels,
        "bbox_min": list(lo),
        "bbox_max": list(hi),
        "voxel_size": transform[0],
        "translation": transform[1],
    }
    out = sys.stdout.buffer
    out.write(json.dumps(header).encode() + b"\n")
    write_voxels(grid, out)
    out.flush()
    return 0


def load_module() -> Any:
    try:
        return importlib.import_module("pyopenvdb")
    except ImportError:
        return importlib.import_module("openvdb")


def main(argv: list[str]) -> int:
    global vdb
    memory = int(argv[1])
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    vdb = load_module()
    try:
        if argv[2] == "inspect":
            return inspect(argv[3])
        return read(argv[3], int(argv[4]), int(argv[5]))
    except (RuntimeError, ValueError, KeyError, IndexError, TypeError) as exc:
        return refuse("bad", f"OpenVDB cannot read the file: {exc}")
    except MemoryError:
        return refuse("too_large", "reading the VDB file needs more memory than is allowed")


if __name__ == "__main__":
    sys.exit(main(sys.argv))
