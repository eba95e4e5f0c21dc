"""svdag's own VDB writer (``svdag.export.vdb_file``) against OpenVDB's reader: tiles at
every level of the 5-4-3 tree, the leaves' bit order, the statistics metadata."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG
from svdag.export import ExportTooLarge
from svdag.export.vdb_file import FILE_VERSION, vdb_masks, write_vdb
from svdag.nodes import DagNodes, InteriorLevel
from svdag_service.builder.reduce import dag_from_voxels
from tests.export.conftest import ORIGIN, SIZE, assert_same_voxels, read_vdb

FULL = np.uint64(0xFFFF_FFFF_FFFF_FFFF)
SUB = 4096  # the sparse octant's offset on each axis


def cube(lo: tuple[int, int, int], side: int) -> NDArray[np.int64]:
    """(side^3, 3) the voxels of a cube."""
    axes = [np.arange(c, c + side, dtype=np.int64) for c in lo]
    out: NDArray[np.int64] = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return out


def _full_index(level: InteriorLevel, first: NDArray[np.int64], below: int) -> int:
    """The index of the level's full node (mask 0xFF, every child ``below``), or -1."""
    for i in np.flatnonzero(level.masks == 0xFF).tolist():
        if np.all(level.children[first[i] : first[i + 1]] == below):
            return int(i)
    return -1


def with_full_octant(sub: DagNodes) -> DagNodes:
    """A DAG one level deeper than ``sub``: its root's octant 0 full, octant 7 ``sub``."""
    leaves = sub.leaves
    full = int(np.flatnonzero(leaves == FULL)[0]) if np.any(leaves == FULL) else -1
    if full < 0:
        leaves, full = np.append(leaves, FULL), leaves.shape[0]
    levels: list[InteriorLevel] = []
    for level in reversed(sub.interior):
        found = _full_index(level, level.first_child(), full)
        if found < 0:
            masks = np.append(level.masks, np.uint8(0xFF))
            children = np.append(level.children, np.full(8, full, np.uint32))
            level, found = InteriorLevel(masks, children), level.nodes
        levels.append(level)
        full = found
    levels.reverse()
    root = InteriorLevel(np.array([0x81], np.uint8), np.array([full, 0], np.uint32))
    return DagNodes(sub.depth + 1, [root, *levels], leaves)


@pytest.fixture(scope="module")
def tiled() -> tuple[DAG, NDArray[np.int64], NDArray[np.int64]]:
    """Depth 13: a full 4096^3 octant (a root tile) and one holding a full 128^3 cube (a
    4096^3 node's tile), full 64^3, 32^3 and 8^3 cubes (128^3 nodes' tiles) and scattered
    voxels (leaves). Also the scattered voxels and the expected tiles' boxes."""
    rng = np.random.default_rng(13)
    shift = np.array([3000, 100, 2000], dtype=np.int64)
    scattered: NDArray[np.int64] = np.unique(rng.integers(0, 900, (3000, 3)) + shift, axis=0)
    cubes = [((128, 256, 384), 128), ((1024, 0, 64), 64), ((2048, 512, 32), 32), ((8, 16, 24), 8)]
    voxels: NDArray[np.int64] = np.concatenate([scattered, *(cube(lo, side) for lo, side in cubes)])
    dag = DAG.from_nodes(
        with_full_octant(dag_from_voxels(voxels, 12)), origin=ORIGIN, voxel_size=SIZE
    )
    boxes = [(np.zeros((1, 3), np.int64), SUB)]
    for lo, side in cubes:
        step = 128 if side >= 128 else 8
        corners = cube((0, 0, 0), side // step) * step + np.asarray(lo) + SUB
        boxes.append((corners, step))
    tiles: NDArray[np.int64] = np.concatenate(
        [np.hstack([lo, lo + step - 1]) for lo, step in boxes]
    )
    return dag, scattered + SUB, tiles


def test_tiles_at_every_level_and_leaves(
    openvdb_python: str, tiled: tuple[DAG, NDArray[np.int64], NDArray[np.int64]], tmp_path: Path
) -> None:
    dag, scattered, tiles = tiled
    path = tmp_path / "tiled.vdb"
    with open(path, "wb") as f:
        write_vdb(dag, f, name="density", metadata={"svdag_depth": dag.depth})
    found = read_vdb(openvdb_python, path, tmp_path, boxes=True)
    (info,) = found["info"]
    assert (
        info["active"] == dag.voxels == SUB**3 + scattered.shape[0] + 128**3 + 64**3 + 32**3 + 8**3
    )
    assert_same_voxels(found["density"], scattered)
    got = found["density_tiles"]
    np.testing.assert_array_equal(got[np.lexsort(got.T[::-1])], tiles[np.lexsort(tiles.T[::-1])])
    meta = info["metadata"]
    assert meta["file_bbox_min"] == [0, 0, 0]
    assert meta["file_bbox_max"] == (scattered.max(axis=0)).tolist()
    assert meta["file_voxel_count"] == dag.voxels
    assert meta["file_compression"] == "active values"
    assert info["voxel_size"] == pytest.approx([SIZE] * 3)
    assert info["index_origin"] == pytest.approx([c + SIZE / 2 for c in ORIGIN])


def test_the_header_is_openvdb_10s(tiled: tuple[DAG, NDArray[np.int64], NDArray[np.int64]]) -> None:
    buf = io.BytesIO()
    write_vdb(tiled[0], buf, name="density", metadata={})
    data = buf.getvalue()
    magic, version, major, minor = struct.unpack_from("<qIII", data)
    assert (magic, version, (major, minor)) == (0x56444220, FILE_VERSION, (10, 0))
    assert data[20] == 1  # grid offsets: the descriptors say where each grid ends


def test_leaf_masks_follow_vdbs_bit_order() -> None:
    """Voxel (x, y, z) of an 8^3 block is VDB bit x << 6 | y << 3 | z, whatever leaf of the
    DAG holds it (leaf dx + 2 dy + 4 dz, bit x + 4 y + 16 z)."""
    rng = np.random.default_rng(3)
    for x, y, z in [(0, 0, 0), (7, 7, 7), (3, 4, 5), *rng.integers(0, 8, (40, 3)).tolist()]:
        masks = np.zeros((1, 8), np.uint64)
        leaf, bit = (x >> 2) + 2 * (y >> 2) + 4 * (z >> 2), (x & 3) + 4 * (y & 3) + 16 * (z & 3)
        masks[0, leaf] = np.uint64(1) << np.uint64(bit)
        got = np.unpackbits(vdb_masks(masks)[0], bitorder="little")
        assert np.flatnonzero(got).tolist() == [x << 6 | y << 3 | z]


def test_a_limit_stops_the_file(tiled: tuple[DAG, NDArray[np.int64], NDArray[np.int64]]) -> None:
    with pytest.raises(ExportTooLarge, match="larger than the limit of 10000 bytes"):
        write_vdb(tiled[0], io.BytesIO(), name="density", metadata={}, limit=10_000)


@pytest.mark.parametrize("depth", [12, 14])
def test_a_full_grid_is_root_tiles(openvdb_python: str, depth: int, tmp_path: Path) -> None:
    """Every voxel set: one root tile per 4096^3 region, no leaf."""
    chain = [InteriorLevel(np.array([0xFF], np.uint8), np.zeros(8, np.uint32))] * (depth - 2)
    dag = DAG.from_nodes(DagNodes(depth, chain, np.array([FULL])))
    path = tmp_path / "full.vdb"
    with open(path, "wb") as f:
        write_vdb(dag, f, name="density", metadata={})
    found = read_vdb(openvdb_python, path, tmp_path, boxes=True)
    assert found["info"][0]["active"] == dag.voxels == (1 << depth) ** 3
    assert found["info"][0]["leaves"] == 0
    corners = cube((0, 0, 0), 1 << (depth - 12)) * SUB
    expected = np.hstack([corners, corners + SUB - 1])
    got = found["density_tiles"]
    np.testing.assert_array_equal(
        got[np.lexsort(got.T[::-1])], expected[np.lexsort(expected.T[::-1])]
    )


def test_the_leaf_buffers_count_toward_the_limit(
    tiled: tuple[DAG, NDArray[np.int64], NDArray[np.int64]],
) -> None:
    """A limit above the topology but below the file (the leaf buffers come last) is
    refused; the file's own size is not."""
    dag = tiled[0]
    whole = io.BytesIO()
    write_vdb(dag, whole, name="density", metadata={})
    size = len(whole.getvalue())
    leaves = int(np.unique(tiled[1] >> 3, axis=0).shape[0])
    with pytest.raises(ExportTooLarge):
        write_vdb(dag, io.BytesIO(), name="density", metadata={}, limit=size - 140 * leaves // 2)
    write_vdb(dag, io.BytesIO(), name="density", metadata={}, limit=size)
