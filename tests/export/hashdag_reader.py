"""A reader of HashDAG's basic-DAG files, written from the layout in ``docs/export.md``.

It shares no code with the exporter: the tests read an export back with it and compare
the voxels (and colours) with the DAG's.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


@dataclass
class HashDag:
    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    levels: int
    words: NDArray[np.uint32]


def read_dag(path: Path) -> HashDag:
    data = path.read_bytes()
    box = struct.unpack_from("<6d", data, 0)
    levels, count = struct.unpack_from("<IQ", data, 48)
    words = np.frombuffer(data, "<u4", count, 60)
    assert len(data) == 60 + 4 * count, "trailing bytes after the words"
    return HashDag(box[:3], box[3:], levels, words)


def _leaf_voxels(low: int, high: int) -> list[tuple[int, int, int, int]]:
    """(bit, x, y, z) of a leaf's set voxels, HashDAG's bit ``4x0+2y0+z0+32x1+16y1+8z1``."""
    mask = low | (high << 32)
    out = []
    for bit in range(64):
        if (mask >> bit) & 1:
            x = ((bit >> 2) & 1) | (((bit >> 5) & 1) << 1)
            y = ((bit >> 1) & 1) | (((bit >> 4) & 1) << 1)
            z = (bit & 1) | (((bit >> 3) & 1) << 1)
            out.append((bit, x, y, z))
    return out


def voxels(
    dag: HashDag, top_levels: int = 0, enclosed: NDArray[np.uint64] | None = None
) -> tuple[NDArray[np.int64], dict[str, int]]:
    """Every set voxel in HashDAG's depth-first order (children by ``h = 4x + 2y + z``, a
    leaf's voxels by its bit), and checks of the node words' counts on the way.

    Args:
        dag: the file's contents.
        top_levels: the colours file's ``topLevels``: above it a node word holds an index.
        enclosed: the colours file's enclosed-leaves array, to check the indices with.

    Returns:
        (n, 3) int64 voxels; counts of the checks made.
    """
    words = [int(w) for w in dag.words]
    leaf_level = dag.levels - 2
    out: list[tuple[int, int, int]] = []
    checked = {"counts": 0, "indices": 0}

    def visit(level: int, index: int, x: int, y: int, z: int) -> int:
        if level == leaf_level:
            for _, lx, ly, lz in _leaf_voxels(words[index], words[index + 1]):
                out.append((4 * x + lx, 4 * y + ly, 4 * z + lz))
            return bin(words[index] | (words[index + 1] << 32)).count("1")
        node = words[index]
        mask = node & 0xFF
        total, slot = 0, 0
        for h in range(8):
            if (mask >> h) & 1:
                slot += 1
                child = words[index + slot]
                dx, dy, dz = (h >> 2) & 1, (h >> 1) & 1, h & 1
                total += visit(level + 1, child, 2 * x + dx, 2 * y + dy, 2 * z + dz)
        if level >= top_levels:
            assert node >> 8 == total, f"level {level}: count {node >> 8} != {total}"
            checked["counts"] += 1
        elif enclosed is not None:
            assert int(enclosed[node >> 8]) == total, f"level {level}: enclosed leaves"
            checked["indices"] += 1
        return total

    if dag.words.size:
        visit(0, 0, 0, 0, 0)
    return np.array(out, dtype=np.int64).reshape(-1, 3), checked


@dataclass
class HashDagColors:
    top_levels: int
    enclosed: NDArray[np.uint64]
    colors: NDArray[np.uint32]


def read_colors(path: Path) -> HashDagColors:
    data = path.read_bytes()
    (top,) = struct.unpack_from("<I", data, 0)
    (n_enclosed,) = struct.unpack_from("<Q", data, 4)
    enclosed = np.frombuffer(data, "<u8", n_enclosed, 12)
    at = 12 + 8 * n_enclosed
    (n_colors,) = struct.unpack_from("<Q", data, at)
    colors = np.frombuffer(data, "<u4", n_colors, at + 8)
    assert len(data) == at + 8 + 4 * n_colors
    return HashDagColors(top, enclosed, colors)


def rgb(colors: NDArray[np.uint32]) -> NDArray[np.uint8]:
    """(n, 3) uint8 of packed ``r | g << 8 | b << 16 | a << 24`` colours."""
    c = colors.astype(np.uint32)
    return np.stack([c & 0xFF, (c >> 8) & 0xFF, (c >> 16) & 0xFF], axis=1).astype(np.uint8)
