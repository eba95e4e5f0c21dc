"""Reads a ``.vdb`` file with OpenVDB's own Python module and dumps what it holds.

Run by the tests with the Python that has the module (Debian's ``/usr/bin/python3`` for
``python3-openvdb``): ``python3 vdb_dump.py IN.vdb OUT_DIR`` writes ``OUT_DIR/info.json``
(per grid: name, type, voxel size, index (0, 0, 0) in world coordinates, metadata,
active voxel count) and, per grid, ``OUT_DIR/{name}.npy``: its active voxels, int64
(n, 3), tiles expanded voxel by voxel, and for a vector or float grid
``{name}_values.npy``, float32 (n, 3) or (n,), their values in the same order.
With ``--boxes``, tiles are not expanded: ``{name}.npy`` holds the voxels of leaf nodes
and ``{name}_tiles.npy``, int64 (t, 6), each active tile's inclusive min and max.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

try:
    import pyopenvdb as vdb
except ImportError:
    import openvdb as vdb


def active(grid: Any, boxes: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every active voxel and its value, tiles expanded (``boxes``: left out), and the
    tiles' boxes (t, 6)."""
    lows, highs, values = [], [], []
    for item in grid.citerOnValues():
        lows.append(item["min"])
        highs.append(item["max"])
        values.append(item["value"])
    if not lows:
        return np.zeros((0, 3), np.int64), np.zeros((0,)), np.zeros((0, 6), np.int64)
    lo, hi = np.array(lows, np.int64), np.array(highs, np.int64)
    vals = np.asarray(values)
    single = np.all(lo == hi, axis=1)
    tiles = np.hstack([lo[~single], hi[~single]])
    coords, out_values = [lo[single]], [vals[single]]
    for i in [] if boxes else np.flatnonzero(~single).tolist():
        axes = [np.arange(a, b + 1) for a, b in zip(lo[i], hi[i], strict=True)]
        cube = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        coords.append(cube)
        out_values.append(np.repeat(vals[i : i + 1], cube.shape[0], axis=0))
    return np.concatenate(coords), np.concatenate(out_values), tiles


def main(source: str, target: str, boxes: bool = False) -> None:
    out = Path(target)
    grids, _ = vdb.readAll(source)
    info = []
    for grid in grids:
        coords, values, tiles = active(grid, boxes)
        np.save(out / f"{grid.name}.npy", coords)
        if boxes:
            np.save(out / f"{grid.name}_tiles.npy", tiles)
        if values.ndim == 2 or grid.valueTypeName == "float":
            np.save(out / f"{grid.name}_values.npy", values.astype(np.float32))
        meta = {
            k: v if isinstance(v, int | float | str) else list(v) for k, v in grid.metadata.items()
        }
        info.append(
            {
                "name": grid.name,
                "type": grid.valueTypeName,
                "class": str(grid.gridClass),
                "background": grid.background if grid.valueTypeName == "float" else None,
                "voxel_size": list(grid.transform.voxelSize()),
                "index_origin": list(grid.transform.indexToWorld((0, 0, 0))),
                "active": grid.activeVoxelCount(),
                "leaves": grid.leafCount(),
                "metadata": meta,
            }
        )
    (out / "info.json").write_text(json.dumps({"grids": info}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], "--boxes" in sys.argv[3:])
