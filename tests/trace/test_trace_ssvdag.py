"""The SSVDAG tracer (trace_ssvdag.cl, tracer/ssvdag_layout.py): the encoded DAG traced as
it is, answers bit for bit the plain tracer's on the plain DAG of the same voxels."""

from __future__ import annotations

import re

import numpy as np
import pytest
from numpy.typing import NDArray
from svdag_opencl.device import kernel_source

from svdag import FormatError
from svdag import format as svdag_format
from svdag.format import encode
from svdag.grid import Grid
from svdag.nodes import DagNodes
from svdag_service.builder.pipeline import BuildOptions, build_mesh, dag_counts
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.builder.ssvdag_encode import encode_ssvdag, symmetric_file
from svdag_service.builder.symmetry import reduce_symmetric
from svdag_service.tracer import render, ssvdag_layout, testrays
from svdag_service.tracer import tracing as trace
from tests.core.test_ssvdag import halfword_levels, rebuild
from tests.paths import MESHES
from tests.trace.test_trace import (
    clustered_voxels,
    random_voxels,
    rays_axis_parallel,
    rays_from_inside,
    rays_from_outside,
    rays_zero_component,
)

F32 = NDArray[np.float32]
KW = {"origin": (0.0, 0.0, 0.0), "voxel_size": 1.0}


def both_files(ijk: NDArray[np.int64], depth: int) -> tuple[bytes, bytes]:
    """The plain and the SSVDAG file of the voxels ``ijk`` (k, 3)."""
    dag = dag_from_voxels(ijk, depth)
    voxels = dag.voxel_count()
    ssvdag = encode_ssvdag(reduce_symmetric(dag), voxels=voxels, **KW)  # type: ignore[arg-type]
    return encode(dag, voxels=voxels, **KW), ssvdag  # type: ignore[arg-type]


def mixed_rays(rng: np.random.Generator, count: int, n: int) -> tuple[F32, F32]:
    """``count`` rays of every kind of test_trace (outside, inside, axis-parallel, a zero
    component), grid coordinates, float32."""
    kinds = (rays_from_outside, rays_from_inside, rays_axis_parallel, rays_zero_component)
    parts = [kind(rng, count // len(kinds), n) for kind in kinds]
    o = np.concatenate([p[0] for p in parts]).astype(np.float32)
    d = np.concatenate([p[1] for p in parts]).astype(np.float32)
    return o, d


def assert_same_hits(plain: bytes, ssvdag: bytes, o: F32, d: F32) -> float:
    """Both kernels on both DAGs: t, voxel and axis equal bit for bit. Returns the
    fraction of rays that hit."""
    p_dag, s_dag = trace.load_dag(plain), trace.load_dag(ssvdag)
    assert isinstance(s_dag, ssvdag_layout.SsvdagDeviceDag)
    assert s_dag.box == p_dag.box
    for kernel in trace.KERNELS:
        a = trace.trace_grid(p_dag, o, d, kernel=kernel)
        b = trace.trace_grid(s_dag, o, d, kernel=kernel)
        bad = np.flatnonzero(
            np.any(a.voxel != b.voxel, axis=1) | (a.t.view(np.uint32) != b.t.view(np.uint32))
        )
        assert bad.size == 0, (
            f"{kernel}: {bad.size} rays differ, e.g. o={o[bad[0]]} d={d[bad[0]]}: plain "
            f"{a.voxel[bad[0]]} t={a.t[bad[0]]}, ssvdag {b.voxel[bad[0]]} t={b.t[bad[0]]}"
        )
        np.testing.assert_array_equal(a.axis, b.axis)
    return float(np.isfinite(a.t).mean())


@pytest.mark.parametrize(("depth", "fraction"), [(3, 0.3), (4, 0.05), (5, 0.02), (6, 0.005)])
def test_random_grids(depth: int, fraction: float) -> None:
    rng = np.random.default_rng(depth)
    plain, ssvdag = both_files(random_voxels(rng, depth, fraction), depth)
    assert assert_same_hits(plain, ssvdag, *mixed_rays(rng, 100_000, 1 << depth)) > 0.05


@pytest.mark.parametrize("depth", [5, 7])
def test_clustered_voxels(depth: int) -> None:
    rng = np.random.default_rng(10 + depth)
    plain, ssvdag = both_files(clustered_voxels(rng, depth), depth)
    assert assert_same_hits(plain, ssvdag, *mixed_rays(rng, 100_000, 1 << depth)) > 0.01


def symmetric_shape(rng: np.random.Generator, depth: int) -> NDArray[np.int64]:
    """Random voxels made symmetric along x, along y ^ z (a diagonal mirror) and, in a
    corner, mirrored copies of one block: the SSVDAG stores far fewer nodes."""
    n = 1 << depth
    g = rng.random((n, n, n)) < 0.01
    g |= g[::-1, :, :]
    g |= g[:, ::-1, ::-1]
    return np.argwhere(g).astype(np.int64)


def test_a_mirror_symmetric_shape() -> None:
    rng = np.random.default_rng(3)
    depth = 7
    ijk = symmetric_shape(rng, depth)
    plain, ssvdag = both_files(ijk, depth)
    sym = reduce_symmetric(dag_from_voxels(ijk, depth))
    assert sym.root_transform == 0
    assert sym.level_nodes()[1] < 4  # the root's octants are mirrors of each other
    assert len(ssvdag) < 0.6 * len(plain)
    assert assert_same_hits(plain, ssvdag, *mixed_rays(rng, 100_000, 1 << depth)) > 0.1


def test_long_pointers() -> None:
    """Levels of more than 8192 nodes: long pointers into interior and leaf levels."""
    rng = np.random.default_rng(5)
    plain, ssvdag = both_files(rng.integers(0, 256, (300_000, 3)), 8)
    _, levels = halfword_levels(ssvdag)
    assert any(h >> 8 for h in levels[-3])  # into an interior level
    assert any(h >> 8 for h in levels[-2])  # into the leaf level
    assert_same_hits(plain, ssvdag, *mixed_rays(rng, 100_000, 256))


@pytest.mark.parametrize(
    ("depth", "voxels"),
    [
        (2, []),
        (2, [(1, 2, 3)]),
        (3, [(1, 2, 3), (1, 6, 7)]),  # docs/format.md's ssvdag examples
        (3, [(0, 0, 0), (7, 0, 0)]),
        (4, []),
        (5, [(31, 31, 31)]),
    ],
)
def test_small_and_empty(depth: int, voxels: list[tuple[int, int, int]]) -> None:
    rng = np.random.default_rng(depth + len(voxels))
    ijk = np.array(voxels, dtype=np.int64).reshape(-1, 3)
    plain, ssvdag = both_files(ijk, depth)
    assert_same_hits(plain, ssvdag, *mixed_rays(rng, 20_000, 1 << depth))


def mesh_files(name: str, depth: int) -> tuple[bytes, bytes]:
    result = build_mesh(MESHES / name, BuildOptions(depth=depth))
    f = svdag_format.decode(result.data)
    dag: DagNodes = svdag_format.to_nodes(f)
    grid = Grid.from_header(f.header)
    counts = dag_counts(dag, voxels=dag.voxel_count(), triangles=None, grid=grid.to_json())
    _, ssvdag = symmetric_file(dag, grid, {"stats": counts})
    return result.data, ssvdag


@pytest.mark.parametrize(
    ("name", "depth"), [("stanford_bunny.obj", 9), ("sponza_decimated.obj", 8)]
)
def test_shared_mesh(name: str, depth: int) -> None:
    """100k of the builds' random test rays and a camera's rays, in grid coordinates."""
    plain, ssvdag = mesh_files(name, depth)
    grid = trace.load_dag(plain).grid
    o, d = grid.to_grid(*testrays.make_rays(grid, 100_000, seed=2))
    co, cd = render.camera_rays(grid, 128, 128, 30.0, 20.0, 40.0)
    rays = np.concatenate([o, co]).astype(np.float32), np.concatenate([d, cd]).astype(np.float32)
    assert assert_same_hits(plain, ssvdag, *rays) > 0.05


def test_mesh_coordinates_and_render() -> None:
    """trace (mesh coordinates) and render_png dispatch on the encoding too."""
    rng = np.random.default_rng(8)
    ijk = symmetric_shape(rng, 6)
    dag = dag_from_voxels(ijk, 6)
    kw = {"voxels": dag.voxel_count(), "origin": (1.0, -2.0, 0.5), "voxel_size": 0.25}
    plain, ssvdag = encode(dag, **kw), encode_ssvdag(reduce_symmetric(dag), **kw)  # type: ignore[arg-type]
    o = rng.uniform(-10, 20, (5000, 3))
    d = rng.normal(size=(5000, 3))
    a, b = trace.trace(plain, o, d), trace.trace(ssvdag, o, d)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.voxel, b.voxel)
    assert render.render_png(plain) == render.render_png(ssvdag)


def test_a_hostile_file_is_refused_before_the_kernels() -> None:
    """A short pointer past its level's nodes: the reader's FormatError, no upload."""
    _, ssvdag = both_files(np.array([[1, 2, 3], [9, 9, 9]], dtype=np.int64), 4)
    header, levels = halfword_levels(ssvdag)
    levels[0][1] = (levels[0][1] & 0xE000) | 0x1FFF
    trace.clear_cache()
    with pytest.raises(FormatError, match="short pointer"):
        trace.load_dag(rebuild(header, levels))
    assert trace.cached_payloads() == 0


def test_the_program_resolves_to_one_text() -> None:
    source = kernel_source("trace_ssvdag")
    assert not re.search(r'^\s*#\s*include\s*"', source, re.MULTILINE)
    assert "#define TRACE_SSVDAG" in source
    assert "kernel void trace_rays_simd" in source


def test_the_portable_lanes_agree() -> None:
    """-DTRACE_NO_GATHER (the lane operations of machines without AVX-512) on long pointers."""
    rng = np.random.default_rng(6)
    plain, ssvdag = both_files(rng.integers(0, 256, (300_000, 3)), 8)
    o, d = mixed_rays(rng, 20_000, 256)
    a = trace.trace_grid(plain, o, d)
    b = trace.trace_grid(ssvdag, o, d, options=("-DTRACE_NO_GATHER",))
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.voxel, b.voxel)
    np.testing.assert_array_equal(a.axis, b.axis)
