"""svdag.DAG: loading, saving, properties, contains, to_dense and iter_voxels."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

import svdag
import svdag.dag
from svdag import DAG, FormatError, SvdagError
from svdag import format as svdag_format
from tests.client.client_helpers import dag_of, random_grid

ORIGIN = (-1.25, 3.0, 0.5)
SIZE = 0.125


def octree_counts(dense: NDArray[np.bool_]) -> tuple[list[int], list[int]]:
    """Per level down to the 4x4x4 leaves: non-empty cubes, and distinct non-empty cubes."""
    n = dense.shape[0]
    depth = n.bit_length() - 1
    svo, dag = [], []
    for level in range(depth - 1):
        side = n >> level
        k = n // side
        cubes = dense.reshape(k, side, k, side, k, side).transpose(0, 2, 4, 1, 3, 5)
        flat = cubes.reshape(k**3, side**3)
        flat = flat[flat.any(axis=1)]
        svo.append(len(flat))
        dag.append(len(np.unique(np.packbits(flat, axis=1), axis=0)))
    if svo[0] == 0:  # an empty grid stores its empty root
        svo[0] = dag[0] = 1
    return svo, dag


@pytest.fixture(scope="module")
def grid() -> NDArray[np.bool_]:
    return random_grid(np.random.default_rng(11), 5, 0.3)


@pytest.fixture(scope="module")
def dag(grid: NDArray[np.bool_]) -> DAG:
    return dag_of(grid, ORIGIN, SIZE)


def test_load_save_round_trip(dag: DAG, tmp_path: Path) -> None:
    data = dag.to_bytes()
    assert DAG.load(data).to_bytes() == data
    assert DAG.load(bytearray(data)).to_bytes() == data
    assert DAG.load(memoryview(data)).to_bytes() == data
    target = tmp_path / "a.svdag"
    dag.save(target)
    assert target.read_bytes() == data
    assert DAG.load(target).to_bytes() == data
    assert DAG.load(str(target)).voxels == dag.voxels
    assert list(tmp_path.iterdir()) == [target]  # no temporary file left behind


def test_properties(dag: DAG, grid: NDArray[np.bool_]) -> None:
    data = dag.to_bytes()
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16 : 16 + hlen])
    assert dag.depth == 5
    assert dag.resolution == 32
    assert dag.voxels == int(grid.sum()) == header["voxels"]
    assert dag.grid.origin == ORIGIN
    assert dag.grid.voxel_size == SIZE
    assert [(lv.nodes, lv.offset, lv.words) for lv in dag.levels] == [
        (lv["nodes"], lv["offset"], lv["words"]) for lv in header["levels"]
    ]
    assert dag.nbytes == len(data) - 16 - hlen == 4 * header["payload_words"]
    assert dag.header == header
    assert "DAG depth=5" in repr(dag)


def test_stats_against_the_dense_grid(dag: DAG, grid: NDArray[np.bool_]) -> None:
    svo, minimal = octree_counts(grid)
    stats = dag.stats
    assert [lv["svo_nodes"] for lv in stats["levels"]] == svo
    assert [lv["dag_nodes"] for lv in stats["levels"]] == minimal
    assert stats["svo_nodes"] == sum(svo)
    assert stats["dag_nodes"] == sum(minimal)
    assert stats["dag_bytes"] == dag.nbytes
    assert stats["voxels"] == grid.sum()
    assert stats["reduction"] == pytest.approx(sum(svo) / sum(minimal))
    assert stats["bits_per_voxel"] == pytest.approx(8 * dag.nbytes / grid.sum())
    # SVO bytes: interior nodes 4 (1 + children), leaves 8 (FORMAT.md).
    interior = sum(4 * (svo[i] + svo[i + 1]) for i in range(len(svo) - 1))
    assert stats["svo_bytes"] == interior + 8 * svo[-1]
    assert stats["grid"] == {"origin": list(ORIGIN), "voxel_size": SIZE}
    stats["levels"].clear()
    assert dag.stats["levels"], "stats hands out a copy"


def test_stats_keep_the_builders_extra_members(grid: NDArray[np.bool_]) -> None:
    plain = dag_of(grid)
    with_extra = DAG.from_nodes(plain.nodes, extra={"stats": {"triangles": 7, "voxels": -1}})
    assert with_extra.stats["triangles"] == 7
    assert with_extra.stats["voxels"] == plain.voxels  # computed members win


@pytest.mark.parametrize("depth", [2, 3, 6])
def test_to_dense_and_iter_voxels(depth: int) -> None:
    rng = np.random.default_rng(depth)
    grid = random_grid(rng, depth, 0.4)
    dag = dag_of(grid)
    assert np.array_equal(dag.to_dense(), grid)
    chunks = list(dag.iter_voxels(chunk_size=64))
    assert all(0 < len(c) <= 64 for c in chunks)
    voxels = np.concatenate(chunks)
    assert voxels.dtype == np.int64
    assert len(voxels) == grid.sum()
    assert np.array_equal(np.unique(voxels, axis=0), np.argwhere(grid))


@pytest.mark.parametrize("depth", [2, 4])
def test_empty_grid(depth: int) -> None:
    n = 1 << depth
    dag = dag_of(np.zeros((n, n, n), dtype=bool))
    assert dag.voxels == 0
    assert dag.stats["dag_nodes"] == 1
    assert not dag.to_dense().any()
    assert list(dag.iter_voxels()) == []
    assert not dag.contains(np.random.default_rng(0).random((50, 3)) * n).any()


def test_large_grid_iterates_but_is_not_dense() -> None:
    from svdag_service.builder.reduce import dag_from_voxels

    ijk = np.array([[0, 0, 0], [1023, 5, 700], [512, 512, 512]])
    dag = DAG.from_nodes(dag_from_voxels(ijk, 10))
    with pytest.raises(ValueError, match="iter_voxels"):
        dag.to_dense()
    found = np.concatenate(list(dag.iter_voxels()))
    assert sorted(map(tuple, found)) == sorted(map(tuple, ijk))
    assert dag.contains(ijk + 0.5).all()
    assert not dag.contains(ijk + np.array([1.5, 0.5, 0.5])).any()


def test_contains_against_the_dense_grid(dag: DAG, grid: NDArray[np.bool_]) -> None:
    rng = np.random.default_rng(5)
    n = grid.shape[0]
    vox = rng.random((20000, 3)) * (n + 4) - 2  # some outside the grid
    points = np.asarray(ORIGIN) + SIZE * vox
    got = dag.contains(points)
    v = np.floor(dag.grid.to_voxel(points)).astype(int)
    inside = np.all((v >= 0) & (v < n), axis=1)
    want = np.zeros(len(points), dtype=bool)
    want[inside] = grid[v[inside, 0], v[inside, 1], v[inside, 2]]
    assert np.array_equal(got, want)
    assert 0 < got.sum() < inside.sum()
    assert got.shape == (20000,)
    assert dag.contains(points.reshape(100, 200, 3)).shape == (100, 200)


def test_contains_at_faces_nan_and_bad_shapes() -> None:
    grid = np.zeros((4, 4, 4), dtype=bool)
    grid[1, 0, 0] = True
    dag = dag_of(grid, (0.0, 0.0, 0.0), 1.0)
    # A point on the face shared by voxels 0 and 1 belongs to voxel 1 (boxes are [lo, hi)).
    assert dag.contains([[1.0, 0.5, 0.5], [2.0, 0.5, 0.5], [0.999, 0.5, 0.5]]).tolist() == [
        True,
        False,
        False,
    ]
    assert dag.contains([[np.nan, 0.5, 0.5], [4.0, 0.0, 0.0], [-0.0, 0.0, 0.0]]).tolist() == [
        False,
        False,
        False,
    ]
    with pytest.raises(ValueError, match="shape"):
        dag.contains(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="shape"):
        dag.contains(1.0)


def test_grid_mapping() -> None:
    grid = np.zeros((4, 4, 4), dtype=bool)
    grid[3, 2, 1] = True
    dag = dag_of(grid, ORIGIN, SIZE)
    center = dag.grid.voxel_center([3, 2, 1])
    assert np.allclose(center, np.asarray(ORIGIN) + SIZE * np.array([3.5, 2.5, 1.5]))
    assert dag.contains(center[None])[0]
    assert np.allclose(dag.grid.to_voxel(center), [3.5, 2.5, 1.5])


def test_one_grid_for_client_and_service(dag: DAG) -> None:
    """svdag.Grid is the grid of the service's builder and tracer too: depth, header, rays."""
    g = dag.grid
    assert isinstance(g, svdag.Grid)
    assert svdag.dag.Grid is svdag.Grid
    assert (g.origin, g.voxel_size, g.depth, g.size) == (ORIGIN, SIZE, 5, 32)
    assert svdag.Grid.from_header(dag.header) == g
    assert g.to_json() == dag.header["grid"] == dag.stats["grid"]
    mesh_o = np.array([[0.0, 1.0, 2.0]])
    mesh_d = np.array([[-0.0, 0.5, 1.0]])
    g_o, g_d = g.to_grid(mesh_o, mesh_d)
    assert g_o.dtype == g_d.dtype == np.float32
    assert np.allclose(g_o, g.to_voxel(mesh_o))
    assert np.allclose(g.to_mesh(g_o), mesh_o)
    assert np.array_equal(g_d, mesh_d / SIZE)
    assert not np.signbit(g_d).any()


def _nonminimal() -> bytes:
    leaves = np.array([5, 5], dtype=np.uint64)  # two equal leaves under one root
    nodes = svdag_format.DagNodes(
        depth=3,
        interior=[
            svdag_format.InteriorLevel(
                masks=np.array([3], np.uint8), children=np.array([0, 1], np.uint32)
            )
        ],
        leaves=leaves,
    )
    return svdag_format.encode(nodes, voxels=4, origin=(0, 0, 0), voxel_size=1.0)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: b"XVDAG" + b[5:], "bad magic"),
        (lambda b: b[:10], "shorter than the 16-byte preamble"),
        (lambda b: b[:-4], "payload is"),
        (lambda b: b + b"\0\0\0\0", "payload is"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 0x40]), "crc32"),
        (lambda b: b[:8] + struct.pack("<Q", 12) + b[16:], "multiple of 8"),
        (lambda b: _nonminimal(), "not minimal"),
    ],
)
def test_malformed_files_raise_format_error(dag: DAG, mutate: object, message: str) -> None:
    assert callable(mutate)
    with pytest.raises(FormatError, match=message) as info:
        DAG.load(mutate(dag.to_bytes()))
    assert isinstance(info.value, SvdagError)
    assert isinstance(info.value, ValueError)


def test_missing_file_is_an_os_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        DAG.load(tmp_path / "nope.svdag")
