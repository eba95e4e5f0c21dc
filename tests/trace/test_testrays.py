"""The tracer on real mesh builds, and the per-build test rays (testrays.check_build)."""

from __future__ import annotations

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag.dag import DAG
from svdag.grid import Grid
from svdag_service.builder.mesh import load_triangles
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.tracer import testrays
from svdag_service.tracer import tracing as trace
from tests.paths import MESHES
from tests.trace.dda_reference import dda
from tests.trace.test_trace import check

BUNNY = MESHES / "stanford_bunny.obj"
STATS_KEYS = {
    "count",
    "seconds",
    "mrays_per_s",
    "hit_fraction",
    "checked",
    "violations",
    "median_gap_voxels",
}


@pytest.fixture(scope="module")
def bunny() -> np.ndarray:
    return load_triangles(BUNNY)


@pytest.fixture(scope="module")
def bunny_6() -> bytes:
    return build_mesh(BUNNY, BuildOptions(depth=6)).data


def rebuilt(data: bytes, voxels: np.ndarray) -> bytes:
    """A file on the same grid as ``data`` holding ``voxels`` (n, 3) instead."""
    header = svdag_format.decode(data).header
    grid = header["grid"]
    dag = dag_from_voxels(voxels, int(header["depth"]))
    return svdag_format.encode(
        dag,
        voxels=len(voxels),
        origin=tuple(grid["origin"]),
        voxel_size=grid["voxel_size"],
    )


def test_tracer_on_a_mesh_build(bunny_6: bytes) -> None:
    """Rays in mesh coordinates through a real build, against the DDA on its dense grid."""
    dag = DAG(bunny_6)
    grid = Grid.from_header(dag.header)
    origins, directions = testrays.make_rays(grid, 20_000, seed=5)
    hits = trace.trace(bunny_6, origins, directions)
    g_o, g_d = grid.to_grid(origins, directions)
    check(dag.to_dense(), g_o.astype(np.float64), g_d.astype(np.float64), hits)
    assert 0.2 < np.isfinite(hits.t).mean() < 0.9


def test_make_rays_aim_at_the_grid() -> None:
    grid = Grid(depth=5, origin=(-1.0, 2.0, 3.0), voxel_size=0.25)
    origins, directions = testrays.make_rays(grid, 5000, seed=1)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    # All start outside the grid, and every one meets its box (a full grid: all hit).
    full = rebuilt_full(grid)
    hits = trace.trace(full, origins, directions)
    assert np.all(np.isfinite(hits.t))
    assert np.all(hits.t > 0)
    again = testrays.make_rays(grid, 5000, seed=1)
    np.testing.assert_array_equal(again[0], origins)


def rebuilt_full(grid: Grid) -> bytes:
    n = grid.size
    ijk = np.argwhere(np.ones((n, n, n), dtype=bool))
    return svdag_format.encode(
        dag_from_voxels(ijk, grid.depth),
        voxels=len(ijk),
        origin=grid.origin,
        voxel_size=grid.voxel_size,
    )


def test_check_build_passes_on_a_real_build(bunny: np.ndarray, bunny_6: bytes) -> None:
    stats = testrays.check_build(bunny_6, bunny, count=50_000, sample=3000, seed=2)
    assert set(stats) == STATS_KEYS
    assert stats["count"] == 50_000
    assert stats["violations"] == 0
    assert stats["checked"] >= 2900  # the bunny fills its grid: few first hits outside it
    assert 0.2 < stats["hit_fraction"] < 0.9
    assert stats["seconds"] > 0
    assert stats["mrays_per_s"] > 0
    # Conservative voxels come a little before the surface: between 0 and ~2 voxels.
    assert 0.0 < stats["median_gap_voxels"] < 2.0


SHARED_MESHES = [
    "adis16480.stl",
    "fandisk.obj",
    "sponza_decimated.obj",
    "stanford_bunny.obj",
    "suzanne.obj",
    "teapot.obj",
]


@pytest.mark.slow
@pytest.mark.parametrize("name", SHARED_MESHES)
def test_every_shared_mesh_at_depth_13_passes_its_test_rays(name: str) -> None:
    """:func:`test_check_build_passes_on_a_real_build` at 8192^3 voxels, each shared mesh."""
    result = build_mesh(MESHES / name, BuildOptions(depth=13))
    assert result.triangles is not None
    stats = testrays.check_build(
        result.data, result.triangles, count=200_000, sample=20_000, seed=13
    )
    assert stats["violations"] == 0
    assert stats["checked"] >= 10_000
    assert 0.0 < stats["hit_fraction"] < 1.0


def test_check_build_catches_missing_voxels(bunny: np.ndarray, bunny_6: bytes) -> None:
    voxels = np.concatenate(list(DAG(bunny_6).iter_voxels()))
    rng = np.random.default_rng(0)
    thinned = rebuilt(bunny_6, voxels[rng.random(len(voxels)) < 0.5])
    stats = testrays.check_build(thinned, bunny, count=3000, sample=3000, seed=2)
    assert stats["violations"] > 100
    # An empty grid: every checked ray that hits the mesh is a violation.
    empty = rebuilt(bunny_6, np.zeros((0, 3), dtype=np.int64))
    stats = testrays.check_build(empty, bunny, count=3000, sample=3000, seed=2)
    grid = Grid.from_header(DAG(empty).header)
    o, d = testrays.make_rays(grid, 3000, seed=2)
    mesh_hits = np.isfinite(testrays.mesh_first_hits(bunny, o, d)).sum()
    assert stats["hit_fraction"] == 0.0
    assert stats["violations"] == mesh_hits > 500
    assert stats["median_gap_voxels"] is None


def test_mesh_first_hits_against_a_plane() -> None:
    """Two triangles making the square z = 1, |x|, |y| <= 1, hit from above and below."""
    square = np.array(
        [
            [[-1, -1, 1], [1, -1, 1], [1, 1, 1]],
            [[-1, -1, 1], [1, 1, 1], [-1, 1, 1]],
        ],
        dtype=np.float64,
    )
    origins = np.array([[0.2, 0.3, 5.0], [0.2, 0.3, -2.0], [3.0, 0.0, 5.0], [0.0, 0.0, 0.0]])
    directions = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0], [0, 0, -1.0]])
    t = testrays.mesh_first_hits(square, origins, directions)
    np.testing.assert_allclose(t[:2], [4.0, 3.0], atol=1e-5)
    assert np.isinf(t[2])
    assert np.isinf(t[3])


def test_reference_agrees_with_itself_on_a_full_grid() -> None:
    """Sanity of the reference: a full grid is hit where each ray enters the box."""
    n = 8
    rng = np.random.default_rng(4)
    o = rng.uniform(-4, n + 4, (500, 3))
    d = rng.normal(size=(500, 3))
    t, v, _ = dda(np.ones((n, n, n), dtype=bool), o, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.minimum((0 - o) / d, (n - o) / d).max(axis=1)
        hi = np.maximum((0 - o) / d, (n - o) / d).min(axis=1)
    enters = np.maximum(lo, 0) <= hi
    np.testing.assert_array_equal(np.isfinite(t), enters)
    np.testing.assert_allclose(t[enters], np.maximum(lo, 0)[enters])
    assert np.all(v[~enters] == -1)
