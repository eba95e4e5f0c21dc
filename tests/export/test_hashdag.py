"""HashDAG exports read back by tests/export/hashdag_reader, written from docs/export.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from svdag import DAG
from svdag.export import ExportError, export_hashdag, export_hashdag_colors, hashdag
from svdag.export.hashdag import COUNT_LIMIT, hashdag_bytes, hashdag_colors_bytes
from svdag.nodes import DagNodes, InteriorLevel
from tests.export import hashdag_reader as reader
from tests.export.conftest import ORIGIN, SIZE, assert_same_voxels, paint


def hashdag_key(voxels: np.ndarray, depth: int) -> np.ndarray:
    """HashDAG's depth-first order as a sort key: the coordinates' bits interleaved from
    the top, x the most significant of each triple, down to the leaf's own bits."""
    key = np.zeros(voxels.shape[0], dtype=np.int64)
    for bit in range(depth - 1, -1, -1):
        for axis in range(3):
            key = (key << 1) | ((voxels[:, axis] >> bit) & 1)
    return key


@pytest.mark.parametrize("name", ["d2", "d3", "d5", "d7", "full-d5", "empty-d4"])
def test_random_grids_round_trip(random_dags: dict[str, DAG], name: str, tmp_path: Path) -> None:
    dag = random_dags[name]
    out = tmp_path / "grid.basic_dag.dag.bin"
    export_hashdag(dag, out)
    assert out.stat().st_size == hashdag_bytes(dag)
    got = reader.read_dag(out)
    assert got.levels == dag.depth
    assert got.box_min == ORIGIN
    assert got.box_max == tuple(o + SIZE * dag.resolution for o in ORIGIN)
    voxels, checked = reader.voxels(got)
    assert_same_voxels(voxels, np.argwhere(dag.to_dense()))
    # depth first in HashDAG's order, and every interior node's count checked
    assert np.all(np.diff(hashdag_key(voxels, dag.depth)) > 0)
    assert checked["counts"] == sum(dag.nodes.svo_level_nodes()[:-1])


def test_the_mesh_round_trips(mesh_dag: DAG, tmp_path: Path) -> None:
    out = tmp_path / "bunny.basic_dag.dag.bin"
    export_hashdag(mesh_dag, out)
    voxels, _ = reader.voxels(reader.read_dag(out))
    assert_same_voxels(voxels, np.argwhere(mesh_dag.to_dense()))
    # the node words are svdag's node sizes: the same word count
    assert reader.read_dag(out).words.size == mesh_dag.nbytes // 4


@pytest.mark.parametrize("name", ["d5-colors", "d2-colors"])
def test_colours_in_hashdags_order(random_dags: dict[str, DAG], name: str, tmp_path: Path) -> None:
    dag = random_dags[name]
    dag_file, colors_file = tmp_path / "c.basic_dag.dag.bin", tmp_path / "c.colors.bin"
    export_hashdag(dag, dag_file)
    export_hashdag_colors(dag, colors_file)
    assert colors_file.stat().st_size == hashdag_colors_bytes(dag)
    got = reader.read_colors(colors_file)
    assert got.top_levels == 0
    assert got.enclosed.size == 0
    voxels, _ = reader.voxels(reader.read_dag(dag_file))
    np.testing.assert_array_equal(reader.rgb(got.colors), paint(voxels))
    assert np.all(got.colors >> 24 == 0xFF)


def test_no_colours_no_colours_file(random_dags: dict[str, DAG], tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="no colours"):
        export_hashdag_colors(random_dags["d5"], tmp_path / "x.bin")
    assert list(tmp_path.iterdir()) == []


def full_dag(depth: int) -> DAG:
    """The full 2^depth grid: one node per level (built as nodes, never as voxels)."""
    level = InteriorLevel(np.array([0xFF], np.uint8), np.zeros(8, np.uint32))
    leaves = np.array([0xFFFF_FFFF_FFFF_FFFF], np.uint64)
    return DAG.from_nodes(DagNodes(depth, [level] * (depth - 2), leaves))


def test_counts_of_2_24_voxels_and_more_are_indices(tmp_path: Path) -> None:
    dag = full_dag(9)  # 2^27 voxels: the root's 2^27 and level 1's 2^24 need indices
    out = tmp_path / "full.basic_dag.dag.bin"
    export_hashdag(dag, out)
    words = reader.read_dag(out).words
    # root, then level 1 at word 9, level 2 at word 18: index 0, index 1, count 2^21
    assert [int(words[i]) for i in (0, 9, 18)] == [0xFF, (1 << 8) | 0xFF, (1 << 29) | 0xFF]
    assert list(words[1:9]) == [9] * 8
    # the leaf: all 64 bits
    assert list(words[-2:]) == [0xFFFF_FFFF] * 2
    assert COUNT_LIMIT == 1 << 24


def test_top_levels_index_the_enclosed_leaves(
    random_dags: dict[str, DAG], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # With counts below 513 (not 2^24) in the count field, the small coloured grid has
    # top levels too: their node words index the colours file's enclosed leaves.
    monkeypatch.setattr(hashdag, "COUNT_LIMIT", 513)
    dag = random_dags["d5-colors"]
    dag_file, colors_file = tmp_path / "t.basic_dag.dag.bin", tmp_path / "t.colors.bin"
    export_hashdag(dag, dag_file)
    export_hashdag_colors(dag, colors_file)
    got = reader.read_colors(colors_file)
    assert got.top_levels >= 1
    assert got.enclosed.size == sum(dag.nodes.level_nodes()[: got.top_levels])
    voxels, checked = reader.voxels(reader.read_dag(dag_file), got.top_levels, got.enclosed)
    assert checked["indices"] >= 1
    assert checked["counts"] >= 1
    np.testing.assert_array_equal(reader.rgb(got.colors), paint(voxels))
