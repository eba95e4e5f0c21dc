"""Reduction to the minimal DAG: exact merging, canonical order, counts."""

from __future__ import annotations

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag_service.builder import reduce as red
from svdag_service.builder.reduce import DagReducer, NodeTable, dag_from_voxels, leaves_from_voxels

from .reference import minimal_dag_counts


def colliding_hash(rows: np.ndarray) -> np.ndarray:
    """Every row hashes alike: only full-key comparison can tell them apart."""
    return np.zeros(rows.shape[0], dtype=np.uint64)


def structured_voxels(rng: np.random.Generator, depth: int, n: int) -> np.ndarray:
    """Voxels with many repeated subtrees: a random motif stamped at random places."""
    size = 1 << depth
    motif = rng.integers(0, 8, (12, 3))
    corners = rng.integers(0, max(size // 8, 1), (n, 1, 3)) * 8
    noise = rng.integers(0, size, (n // 4, 3))
    return np.concatenate([(corners + motif).reshape(-1, 3), noise]) % size


@pytest.mark.parametrize("depth", [2, 3, 4, 5, 6])
def test_node_counts_match_independent_reference(depth: int) -> None:
    rng = np.random.default_rng(depth)
    voxels = structured_voxels(rng, depth, 40)
    dag = dag_from_voxels(voxels, depth)
    assert dag.level_nodes() == minimal_dag_counts(voxels, depth)
    assert svdag_format.is_minimal(dag)
    assert dag.voxel_count() == len(np.unique(voxels, axis=0))


def test_empty_grid() -> None:
    for depth in (2, 3, 6):
        dag = dag_from_voxels(np.zeros((0, 3), np.int64), depth)
        assert dag.level_nodes()[0] == 1
        assert dag.voxel_count() == 0
        data = svdag_format.encode(dag, voxels=0, origin=(0, 0, 0), voxel_size=1.0)
        back = svdag_format.to_nodes(svdag_format.decode(data))
        assert back.level_nodes() == dag.level_nodes()


def test_node_table_is_exact_under_collisions(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(red, "row_hash", colliding_hash)
    rng = np.random.default_rng(1)
    table = NodeTable(8, capacity=4)
    seen: dict[bytes, int] = {}
    for _ in range(5):
        keys = rng.integers(0, 3, (120, 8)).astype(np.uint32)
        ids = table.insert(keys)
        for key, i in zip(keys, ids, strict=True):
            assert seen.setdefault(key.tobytes(), int(i)) == int(i)
    assert table.count == len(seen)
    assert len(set(seen)) == len(set(seen.values()))


def test_node_table_grows_and_keeps_ids() -> None:
    rng = np.random.default_rng(2)
    table = NodeTable(2, capacity=4)
    keys = rng.integers(0, 1 << 20, (10_000, 2)).astype(np.uint32)
    first = table.insert(keys)
    again = table.insert(keys[::-1])
    assert np.array_equal(first[::-1], again)
    assert np.array_equal(table.rows[first], keys)


@pytest.mark.parametrize("brick_depth", [2, 3, 4])
def test_bricks_give_the_same_dag(brick_depth: int) -> None:
    depth = 6
    rng = np.random.default_rng(5)
    voxels = structured_voxels(rng, depth, 60)
    whole = dag_from_voxels(voxels, depth)
    codes, masks = leaves_from_voxels(voxels)
    reducer = DagReducer(depth)
    top = depth - brick_depth
    shift = np.uint64(3 * (brick_depth - 2))
    brick_of = codes >> shift
    roots_codes, roots_ids = [], []
    for brick in np.unique(brick_of):
        sel = brick_of == brick
        c, i = reducer.add_leaves(codes[sel], masks[sel], top)
        roots_codes.append(c)
        roots_ids.append(i)
    _, root = reducer.ascend(top, np.concatenate(roots_codes), np.concatenate(roots_ids), 0)
    bricked = reducer.finalize(int(root[0]))
    a = svdag_format.encode(whole, voxels=1, origin=(0, 0, 0), voxel_size=1.0)
    b = svdag_format.encode(bricked, voxels=1, origin=(0, 0, 0), voxel_size=1.0)
    assert a == b


def test_svo_counts() -> None:
    voxels = np.array([[0, 0, 0], [1, 0, 0], [8, 8, 8], [12, 12, 12], [15, 0, 15]])
    dag = dag_from_voxels(voxels, 4)
    # Level 1: octants 0, 5 and 7; leaves (0,0,0) with two voxels, (2,2,2), (3,3,3), (3,0,3).
    assert dag.svo_level_nodes() == [1, 3, 4]
    assert dag.voxel_count() == 5
    # Root 4 (1 + 3); level 1: 4 (1 + 1) + 4 (1 + 2) + 4 (1 + 1); leaves 4 x 8.
    assert dag.svo_bytes() == 16 + 8 + 12 + 8 + 32


@pytest.mark.parametrize("brick_depth", [2, 4, 6])
def test_the_reducers_octree_counts_are_the_walked_ones(brick_depth: int) -> None:
    """The builder's DAG carries the octree counts the reducer kept (no pass down the
    levels): they equal the counts walked from the DAG's arrays."""
    depth = 7
    voxels = structured_voxels(np.random.default_rng(11), depth, 200)
    codes, masks = leaves_from_voxels(voxels)
    reducer = DagReducer(depth)
    shift = np.uint64(3 * (brick_depth - 2))
    tops: list[tuple[np.ndarray, np.ndarray]] = []
    for brick in np.unique(codes >> shift):
        sel = (codes >> shift) == brick
        tops.append(reducer.add_leaves(codes[sel], masks[sel], depth - brick_depth))
    top_codes = np.concatenate([c for c, _ in tops])
    top_ids = np.concatenate([i for _, i in tops])
    _, root = reducer.ascend(depth - brick_depth, top_codes, top_ids, 0)
    given = reducer.finalize(int(root[0]))
    walked = svdag_format.DagNodes(given.depth, given.interior, given.leaves)
    assert given.svo_level_nodes() == walked.svo_level_nodes()
    assert given.voxel_count() == walked.voxel_count() == len(np.unique(voxels, axis=0))
    assert given.svo_bytes() == walked.svo_bytes()
