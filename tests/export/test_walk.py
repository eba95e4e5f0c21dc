"""svdag.export.walk: the leaves and tiles of a DAG, their order and their bases."""

from __future__ import annotations

import numpy as np
import pytest

from svdag import DAG
from svdag.export.hashdag import HASHDAG_ORDER
from svdag.export.walk import leaf_prefix, walk
from svdag.voxel_order import depth_first_index
from tests.export.conftest import assert_same_voxels

_LOCAL = np.array([[b & 3, (b >> 2) & 3, (b >> 4) & 3] for b in range(64)], dtype=np.int64)


def walked_voxels(dag: DAG, **options: object) -> tuple[np.ndarray, int]:
    """Every voxel the walk covers (tiles expanded) and the number of tile voxels."""
    parts: list[np.ndarray] = []
    tile_voxels = 0
    for piece in walk(dag.nodes, **options):  # type: ignore[arg-type]
        side = 1 << (dag.depth - piece.level)
        if piece.full:
            cube = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
            parts.extend(o + cube for o in piece.origin)
            tile_voxels += side**3 * piece.origin.shape[0]
            continue
        bits, _ = leaf_prefix(dag.nodes.leaves[piece.node])
        leaf, bit = np.nonzero(bits)
        parts.append(piece.origin[leaf] + _LOCAL[bit])
    return (np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)), tile_voxels


@pytest.mark.parametrize("name", ["d2", "d3", "d5", "d7", "full-d5", "empty-d4"])
def test_walk_covers_the_voxels_once(random_dags: dict[str, DAG], name: str) -> None:
    dag = random_dags[name]
    expected = np.argwhere(dag.to_dense())
    for options in ({}, {"tiles_from": 3}, {"max_nodes": 3}, {"tiles_from": 2, "max_nodes": 5}):
        got, _ = walked_voxels(dag, **options)
        assert_same_voxels(got, expected)


def test_full_subtrees_become_tiles(random_dags: dict[str, DAG]) -> None:
    _, tiles = walked_voxels(random_dags["d7"], tiles_from=3)
    assert tiles >= 16**3 + 8**3  # the grid's full cubes
    pieces = list(walk(random_dags["full-d5"].nodes, tiles_from=3))
    assert [(p.level, p.full, p.origin.tolist()) for p in pieces] == [(0, True, [[0, 0, 0]])]


def test_x_range_keeps_the_subtrees_meeting_it(random_dags: dict[str, DAG]) -> None:
    dag = random_dags["d7"]
    dense = dag.to_dense()
    for lo, hi in ((0, 4), (36, 52), (124, 128)):
        got, _ = walked_voxels(dag, x_range=(lo, hi))
        inside = got[(got[:, 0] >= lo) & (got[:, 0] < hi)]
        assert_same_voxels(inside, np.argwhere(dense[lo:hi]) + np.array([lo, 0, 0]))
        assert got[:, 0].min() >= lo - lo % 4
        assert got[:, 0].max() < hi + 4


@pytest.mark.parametrize("order", [tuple(range(8)), HASHDAG_ORDER])
def test_leaves_come_depth_first_with_their_bases(
    random_dags: dict[str, DAG], order: tuple[int, ...]
) -> None:
    dag = random_dags["d7"]
    corners, bases = [], []
    for piece in walk(dag.nodes, order=order, with_base=True, max_nodes=7):
        assert not piece.full
        assert piece.base is not None
        corners.append(piece.origin)
        bases.append(piece.base)
    corner = np.concatenate(corners)
    base = np.concatenate(bases)
    # Each leaf's base is the depth-first index of its first set voxel.
    first_bit = np.array([int(m & -m).bit_length() - 1 for m in dag.nodes.leaves.tolist()])
    nodes = np.concatenate([p.node for p in walk(dag.nodes, order=order, max_nodes=7)])
    first_voxel = corner + _LOCAL[first_bit[nodes]]
    np.testing.assert_array_equal(base, depth_first_index(dag.nodes, first_voxel))
    # Leaves in the walk's order: by the key that interleaves the bits in that order.
    rank = np.argsort(order)  # position of child c among its siblings
    cell = corner >> 2
    key = np.zeros(corner.shape[0], dtype=np.int64)
    for bit in range(dag.depth - 3, -1, -1):
        c = ((cell >> bit) & 1) @ np.array([1, 2, 4])
        key = key * 8 + rank[c]
    assert np.all(np.diff(key) > 0)
    if order == tuple(range(8)):
        assert np.all(np.diff(base.astype(np.int64)) > 0)
