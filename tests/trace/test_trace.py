"""The OpenCL DAG tracer (trace.cl) against a dense-grid DDA in numpy, at small depths."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag.format import SvdagFile, decode, encode
from svdag.grid import Grid
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.tracer import layout
from svdag_service.tracer import tracing as trace
from tests.trace.dda_reference import box_gap, dda, dense_grid

F64 = NDArray[np.float64]


def make_file(
    ijk: NDArray[np.int64],
    depth: int,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    voxel_size: float = 1.0,
) -> bytes:
    dag = dag_from_voxels(ijk, depth)
    voxels = len(np.unique(ijk.reshape(-1, 3), axis=0)) if ijk.size else 0
    return encode(dag, voxels=voxels, origin=origin, voxel_size=voxel_size)


def random_voxels(rng: np.random.Generator, depth: int, fraction: float) -> NDArray[np.int64]:
    n = 1 << depth
    grid = rng.random((n, n, n)) < fraction
    return np.argwhere(grid).astype(np.int64)


def clustered_voxels(rng: np.random.Generator, depth: int) -> NDArray[np.int64]:
    """A few dense blobs in empty space (empty space at every level)."""
    n = 1 << depth
    parts = []
    for _ in range(4):
        size = max(1, n // 8)
        corner = rng.integers(0, n - size + 1, 3)
        block = rng.random((size, size, size)) < 0.5
        parts.append(np.argwhere(block) + corner)
    return np.concatenate(parts).astype(np.int64)


def unit(v: F64) -> F64:
    out: F64 = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


def rays_from_outside(rng: np.random.Generator, count: int, n: int) -> tuple[F64, F64]:
    """From a sphere around the grid towards points in (and a little beyond) the grid."""
    centre = np.full(3, n / 2)
    origins = centre + 1.5 * n * unit(rng.normal(size=(count, 3)))
    targets = rng.uniform(-0.2 * n, 1.2 * n, (count, 3))
    return origins, unit(targets - origins)


def rays_from_inside(rng: np.random.Generator, count: int, n: int) -> tuple[F64, F64]:
    return rng.uniform(0, n, (count, 3)), unit(rng.normal(size=(count, 3)))


def rays_axis_parallel(rng: np.random.Generator, count: int, n: int) -> tuple[F64, F64]:
    origins = rng.uniform(-2, n + 2, (count, 3))
    directions = np.zeros((count, 3))
    axis = rng.integers(0, 3, count)
    directions[np.arange(count), axis] = rng.choice([-1.0, 1.0], count)
    return origins, directions


def rays_zero_component(rng: np.random.Generator, count: int, n: int) -> tuple[F64, F64]:
    origins = rng.uniform(-0.5 * n, 1.5 * n, (count, 3))
    directions = rng.normal(size=(count, 3))
    directions[np.arange(count), rng.integers(0, 3, count)] = 0.0
    return origins, unit(directions)


RAY_KINDS = {
    "outside": rays_from_outside,
    "inside": rays_from_inside,
    "axis": rays_axis_parallel,
    "zero": rays_zero_component,
}


def check(
    grid: NDArray[np.bool_],
    origins: F64,
    directions: F64,
    hits: trace.Hits,
    t_max: float | F64 = np.inf,
    max_ties: float = 0.05,
) -> None:
    """The tracer's hits against the reference on the very float32 rays it traced."""
    o = origins.astype(np.float32).astype(np.float64)
    d = directions.astype(np.float32).astype(np.float64)
    t_ref, v_ref, tie = dda(grid, o, d, t_max)
    t = hits.t.astype(np.float64)
    speed = np.linalg.norm(d, axis=1)
    n = grid.shape[0]
    tol = (1e-4 + 2e-6 * (np.abs(t_ref[np.isfinite(t_ref)]).max(initial=n) * speed.max() + n)) / (
        speed
    )
    assert tie.mean() <= max_ties, f"{tie.mean():.3f} of the rays are ties: a weak test"

    clear = ~tie
    bad = clear & np.any(hits.voxel != v_ref, axis=1)
    assert not bad.any(), (
        f"{bad.sum()} rays disagree, e.g. o={o[bad][0]}, d={d[bad][0]}: "
        f"tracer {hits.voxel[bad][0]} t={t[bad][0]}, reference {v_ref[bad][0]} t={t_ref[bad][0]}"
    )
    ref_hit = np.isfinite(t_ref)
    assert np.array_equal(np.isfinite(t[clear]), ref_hit[clear])
    both = clear & ref_hit
    np.testing.assert_array_less(np.abs(t[both] - t_ref[both]), tol[both])
    assert np.all(hits.axis[~np.isfinite(t)] == -1)

    # The face the ray entered through: the hit point lies on that face of the voxel.
    entered = both & (hits.axis >= 0)
    rows = np.flatnonzero(entered)
    a = hits.axis[rows].astype(np.int64)
    plane = hits.voxel[rows, a] + (d[rows, a] < 0)
    at = o[rows, a] + t[rows] * d[rows, a]
    np.testing.assert_array_less(np.abs(at - plane), 1e-3 + 1e-5 * n)
    # axis -1 only when the origin is inside the hit voxel (t = 0).
    assert np.all(t[both & (hits.axis < 0)] == 0)

    # Ties: whatever the tracer answers must still be a set voxel the ray reaches
    # (within the tolerance), at that voxel's entry, and not after the reference's hit.
    k = np.flatnonzero(tie & np.isfinite(t))
    if k.size:
        vk = hits.voxel[k]
        assert grid[vk[:, 0], vk[:, 1], vk[:, 2]].all()
        enter, gap = box_gap(vk, o[k], d[k])
        assert np.all(gap <= 1e-3)
        np.testing.assert_array_less(np.abs(enter - t[k]), tol[k] + 1e-3 / speed[k])
        assert np.all(t[k] <= t_ref[k] + tol[k] + 1e-3 / speed[k])


@pytest.mark.parametrize("depth", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("kind", sorted(RAY_KINDS))
def test_random_voxels(depth: int, kind: str) -> None:
    rng = np.random.default_rng(1000 * depth + sorted(RAY_KINDS).index(kind))
    n = 1 << depth
    for fraction in (0.002, 0.03, 0.3):
        ijk = random_voxels(rng, depth, fraction)
        data = make_file(ijk, depth)
        origins, directions = RAY_KINDS[kind](rng, 4000, n)
        hits = trace.trace_grid(data, origins, directions)
        check(dense_grid(ijk, depth), origins, directions, hits)


@pytest.mark.parametrize("depth", [4, 6])
def test_clustered_voxels(depth: int) -> None:
    rng = np.random.default_rng(7 + depth)
    n = 1 << depth
    ijk = clustered_voxels(rng, depth)
    data = make_file(ijk, depth)
    grid = dense_grid(ijk, depth)
    for kind in sorted(RAY_KINDS):
        origins, directions = RAY_KINDS[kind](rng, 5000, n)
        check(grid, origins, directions, trace.trace_grid(data, origins, directions))


def test_the_tracer_finds_hits() -> None:
    """Guard against a vacuous comparison: the rays above do hit, miss and start inside."""
    rng = np.random.default_rng(3)
    depth = 5
    ijk = random_voxels(rng, depth, 0.03)
    data = make_file(ijk, depth)
    origins, directions = rays_from_outside(rng, 4000, 1 << depth)
    hits = trace.trace_grid(data, origins, directions)
    hit = np.isfinite(hits.t)
    assert 0.2 < hit.mean() < 0.95
    assert np.all(hits.voxel[~hit] == -1)


def test_origins_inside_set_voxels() -> None:
    rng = np.random.default_rng(11)
    depth = 5
    ijk = random_voxels(rng, depth, 0.1)
    data = make_file(ijk, depth)
    chosen = ijk[rng.integers(0, len(ijk), 2000)]
    origins = chosen + rng.uniform(0.01, 0.99, (2000, 3))
    directions = unit(rng.normal(size=(2000, 3)))
    hits = trace.trace_grid(data, origins, directions)
    assert np.all(hits.t == 0)
    np.testing.assert_array_equal(hits.voxel, chosen)
    assert np.all(hits.axis == -1)
    check(dense_grid(ijk, depth), origins, directions, hits)


def test_rays_that_miss_the_grid() -> None:
    rng = np.random.default_rng(12)
    depth = 4
    n = 1 << depth
    data = make_file(np.argwhere(np.ones((n, n, n), dtype=bool)), depth)  # every voxel set
    centre = np.full(3, n / 2)
    out = unit(rng.normal(size=(3000, 3)))
    origins = centre + 2 * n * out
    hits = trace.trace_grid(data, origins, out)  # pointing away from the grid
    assert np.all(np.isinf(hits.t))
    assert np.all(hits.voxel == -1)
    # Pointing at the grid, a full grid is hit where the ray enters its box.
    hits = trace.trace_grid(data, origins, -out)
    t_ref, v_ref, _ = dda(np.ones((n, n, n), dtype=bool), origins, -out)
    np.testing.assert_allclose(hits.t, t_ref, atol=1e-4)
    np.testing.assert_array_equal(hits.voxel, v_ref)


def test_empty_grid() -> None:
    rng = np.random.default_rng(13)
    for depth in (2, 3, 6):
        data = make_file(np.zeros((0, 3), dtype=np.int64), depth)
        origins, directions = rays_from_inside(rng, 1000, 1 << depth)
        hits = trace.trace_grid(data, origins, directions)
        assert np.all(np.isinf(hits.t))
        assert np.all(hits.voxel == -1)


def test_t_max() -> None:
    rng = np.random.default_rng(14)
    depth = 5
    n = 1 << depth
    ijk = random_voxels(rng, depth, 0.01)
    data = make_file(ijk, depth)
    grid = dense_grid(ijk, depth)
    origins, directions = rays_from_outside(rng, 5000, n)
    full = trace.trace_grid(data, origins, directions)
    t_max = rng.uniform(0.5 * n, 2.5 * n, 5000)
    hits = trace.trace_grid(data, origins, directions, t_max)
    check(grid, origins, directions, hits, t_max)
    kept = full.t <= t_max.astype(np.float32)
    assert 0.1 < kept.mean() < 0.9
    assert np.isfinite(full.t[~kept]).any()
    np.testing.assert_array_equal(hits.t[kept], full.t[kept])
    assert np.all(np.isinf(hits.t[~kept]))
    # A scalar t_max is broadcast (the kernels read one value for all).
    for kernel in trace.KERNELS:
        one = trace.trace_grid(data, origins, directions, 1.6 * n, kernel=kernel)
        check(grid, origins, directions, one, 1.6 * n)
        each = trace.trace_grid(data, origins, directions, np.full(5000, 1.6 * n), kernel=kernel)
        np.testing.assert_array_equal(one.t, each.t)
        np.testing.assert_array_equal(one.voxel, each.voxel)
        assert 0.1 < np.isfinite(one.t).mean() < np.isfinite(full.t).mean()


def test_mesh_coordinates_and_cache() -> None:
    """``trace`` maps rays through the header's grid and caches the payload on the device."""
    rng = np.random.default_rng(15)
    depth = 5
    n = 1 << depth
    origin, size = (-3.25, 10.0, 0.5), 0.0625
    ijk = random_voxels(rng, depth, 0.02)
    data = make_file(ijk, depth, origin, size)
    g_o, g_d = rays_from_outside(rng, 3000, n)
    mesh_o = g_o * size + np.array(origin)
    mesh_d = 3.0 * g_d * size  # t is the same in both frames up to the factor 3
    trace.clear_cache()
    hits = trace.trace(data, mesh_o, mesh_d)
    assert trace.cached_payloads() == 1
    grid_rays = Grid.from_header(decode(data).header).to_grid(mesh_o, mesh_d)
    g_origins, g_directions = (r.astype(np.float64) for r in grid_rays)
    check(dense_grid(ijk, depth), g_origins, g_directions, hits)
    np.testing.assert_allclose(
        hits.t[np.isfinite(hits.t)] * 3.0,
        trace.trace_grid(data, g_o, g_d).t[np.isfinite(hits.t)],
        rtol=1e-4,
    )
    t, voxel = trace.trace_rays(data, mesh_o, mesh_d)
    np.testing.assert_array_equal(t, hits.t)
    np.testing.assert_array_equal(voxel, hits.voxel)
    # Same payload, other placement: one device copy; another payload: a second one.
    trace.trace(make_file(ijk, depth, (0.0, 0.0, 0.0), 1.0), g_o, g_d)
    assert trace.cached_payloads() == 1
    trace.trace(make_file(ijk[1:], depth), g_o, g_d)
    assert trace.cached_payloads() == 2
    handle = trace.load_dag(data)
    assert trace.load_dag(handle) is handle
    np.testing.assert_array_equal(trace.trace(handle, mesh_o, mesh_d).voxel, hits.voxel)


def test_negative_zero_and_exact_planes() -> None:
    """-0.0 components and origins on voxel planes (the ray lies in a face)."""
    depth = 4
    n = 1 << depth
    ijk = np.array([[3, 5, 7], [3, 5, 12], [10, 2, 2]], dtype=np.int64)
    data = make_file(ijk, depth)
    # Along +z through the middle of voxel column (3, 5): hits (3, 5, 7) at z = 7.
    o = np.array([[3.5, 5.5, -4.0], [3.5, 5.5, 9.5], [3.5, 5.5, 20.0]])
    d = np.array([[-0.0, -0.0, 1.0], [0.0, -0.0, 1.0], [-0.0, 0.0, -1.0]])
    hits = trace.trace_grid(data, o, d)
    np.testing.assert_array_equal(hits.voxel, [[3, 5, 7], [3, 5, 12], [3, 5, 12]])
    np.testing.assert_allclose(hits.t, [11.0, 2.5, 7.0])
    np.testing.assert_array_equal(hits.axis, [2, 2, 2])
    # A ray lying in the plane x = 4, a face of voxel (3, 5, 7) whose neighbour across
    # it, (4, 5, 7), is empty: an exact face tie. The tracer may take either side: a hit
    # of (3, 5, 7) at t = 8 or a miss, nothing else.
    for d_x in (0.0, -0.0):
        hits = trace.trace_grid(data, [[4.0, 5.5, -1.0]], [[d_x, 0.0, 1.0]])
        answer = (hits.voxel[0].tolist(), float(hits.t[0]))
        assert answer in (([3, 5, 7], 8.0), ([-1, -1, -1], np.inf))
    # Zero components on every axis but one, origin far outside.
    hits = trace.trace_grid(data, [[10.5, 2.5, 1e4]], [[0.0, 0.0, -1.0]])
    np.testing.assert_array_equal(hits.voxel, [[10, 2, 2]])
    assert hits.t[0] == pytest.approx(1e4 - 3.0)
    # Beside the grid, parallel to it: a miss.
    hits = trace.trace_grid(data, [[n + 0.5, 2.5, -1.0]], [[0.0, 0.0, 1.0]])
    assert np.isinf(hits.t[0])


def test_the_last_child_along_the_ray() -> None:
    """In the root the ray runs through children 0, 1, 3 and 7; only the last is set."""
    depth = 4
    # o + t d crosses x = 8 at t = 7.5, y = 8 at 10, z = 8 at 15 and leaves at x = 16,
    # t = 15.5: it enters voxel (15, 11, 8) through its z face at t = 15. The other
    # voxels fill children 2, 4, 5 and 6, off the ray.
    ijk = np.array([[15, 11, 8], [0, 15, 0], [0, 0, 15], [15, 0, 15], [0, 15, 15]])
    data = make_file(ijk, depth)
    origins, directions = [[0.5, 0.5, 0.5]] * 2, [[1.0, 0.75, 0.5]] * 2
    for kernel in trace.KERNELS:
        hits = trace.trace_grid(data, origins, directions, [np.inf, 14.9], kernel=kernel)
        assert hits.t[0] == 15.0
        assert hits.voxel[0].tolist() == [15, 11, 8]
        assert hits.axis[0] == 2
        assert np.isinf(hits.t[1])  # ends before
        assert hits.voxel[1].tolist() == [-1, -1, -1]


@pytest.mark.parametrize("depth", [2, 3, 4, 6])
def test_pack_words(depth: int) -> None:
    """The device layout: nodes below the root lose their mask words, each pointer
    names its child's first pointer (a leaf's first word) and carries its mask."""
    rng = np.random.default_rng(30 + depth)
    words = decode(make_file(random_voxels(rng, depth, 0.05), depth)).words
    packed = layout.pack_words(words, depth)
    levels = list(layout.pointer_levels(words, depth))
    interior = sum(len(np.unique(p)) for lv, _, p in levels if lv + 1 < depth - 2)
    assert len(packed) == len(words) - interior
    assert packed[0] == words[0]  # the root's mask
    # Walk both layouts from the root (old: file, new: device) and compare each child
    # (an interior child's pointers at the next level).
    old, new = np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.int64)
    for lv, _, _ in levels:
        masks = words[old] & 0xFF
        old_next, new_next = [], []
        for c in range(8):
            has = (masks >> c) & 1 == 1
            rank = layout._POPCOUNT8[masks[has] & ((1 << c) - 1)]
            child = words[old[has] + 1 + rank].astype(np.int64)
            pointer = packed[new[has] + rank]
            at = (pointer & 0xFFFFFF).astype(np.int64)
            if lv + 1 < depth - 2:
                np.testing.assert_array_equal(pointer >> 24, words[child] & 0xFF)
            else:
                blocks = layout.leaf_blocks(words[child], words[child + 1])
                np.testing.assert_array_equal(pointer >> 24, blocks)
                np.testing.assert_array_equal(packed[at], words[child])
                np.testing.assert_array_equal(packed[at + 1], words[child + 1])
            old_next.append(child)
            new_next.append(at)
        old, new = np.concatenate(old_next), np.concatenate(new_next)
    assert depth > 2 or np.array_equal(packed, words)


def test_rays_per_item() -> None:
    assert trace.rays_per_item(1_000_000, 2) == trace.RAYS_PER_ITEM  # long work-items
    assert trace.rays_per_item(40_000, 2) == 2500  # 16 work-items: 8 a compute unit
    assert trace.rays_per_item(1000, 2) == trace.MIN_RAYS_PER_ITEM
    assert trace.rays_per_item(0, 0) == trace.MIN_RAYS_PER_ITEM


@pytest.mark.parametrize("depth", [2, 3, 5, 7])
def test_occupied_box(depth: int) -> None:
    rng = np.random.default_rng(40 + depth)
    n = 1 << depth
    for count in (1, 2, 5, 40):
        corner = rng.integers(0, n, 3)
        ijk = corner + rng.integers(0, n, (count, 3)) % (n - corner)
        box = layout.occupied_box(decode(make_file(ijk, depth)).words, depth)
        assert box == (tuple(ijk.min(axis=0).tolist()), tuple((ijk.max(axis=0) + 1).tolist()))
    full = np.array([[0, 0, 0], [n - 1, n - 1, n - 1]])
    assert layout.occupied_box(decode(make_file(full, depth)).words, depth) == ((0,) * 3, (n,) * 3)
    empty = decode(make_file(np.zeros((0, 3), dtype=np.int64), depth)).words
    assert layout.occupied_box(empty, depth) == ((0,) * 3, (0,) * 3)


def tie_rays(rng: np.random.Generator, count: int, n: int) -> tuple[F64, F64]:
    """Integer and half-integer origins, directions of small integers: rays through
    voxel edges and corners, along faces, and starting on planes."""
    origins = rng.integers(-2, 2 * n + 3, (count, 3)) / 2.0
    directions = rng.integers(-2, 3, (count, 3)).astype(np.float64)
    return origins, directions


@pytest.mark.parametrize("depth", [3, 5])
def test_the_box_changes_no_hit(depth: int) -> None:
    """Tracing only the box of the set voxels gives what tracing the whole grid gives:
    the same t and voxel; the same face axis but where the ray enters through an edge
    (the hit point on two faces) or starts on the voxel's face (axis -1, origin in the
    closed voxel, or that face's axis)."""
    rng = np.random.default_rng(60 + depth)
    n = 1 << depth
    lo = rng.integers(1, n // 4 + 1, 3)
    ijk = lo + np.argwhere(rng.random((n // 2, n // 2 + 1, n // 2 - 1)) < 0.3)
    dag = trace.load_dag(make_file(ijk, depth))
    assert dag.box == (tuple(ijk.min(axis=0).tolist()), tuple((ijk.max(axis=0) + 1).tolist()))
    whole = dataclasses.replace(dag, box=((0, 0, 0), (n, n, n)))
    parts = [RAY_KINDS[kind](rng, 2000, n) for kind in sorted(RAY_KINDS)]
    parts.append(tie_rays(rng, 20000, n))
    origins = np.concatenate([p[0] for p in parts])
    directions = np.concatenate([p[1] for p in parts])
    t_max = np.where(rng.random(len(origins)) < 0.5, np.inf, rng.uniform(0, 2 * n, len(origins)))
    for kernel in trace.KERNELS:
        boxed = trace.trace_grid(dag, origins, directions, t_max, kernel=kernel)
        full = trace.trace_grid(whole, origins, directions, t_max, kernel=kernel)
        np.testing.assert_array_equal(boxed.t, full.t)
        np.testing.assert_array_equal(boxed.voxel, full.voxel)
        assert 0.05 < np.isfinite(boxed.t).mean() < 0.9
        differ = boxed.axis != full.axis
        assert differ.mean() < 0.01
        inside = differ & ((boxed.axis < 0) | (full.axis < 0))
        assert np.all(boxed.t[inside] == 0)
        edge = np.flatnonzero(differ & ~inside)
        o = origins[edge].astype(np.float32).astype(np.float64)
        d = directions[edge].astype(np.float32).astype(np.float64)
        t = boxed.t[edge].astype(np.float64)
        rows = np.arange(edge.size)
        for axis in (boxed.axis[edge], full.axis[edge]):
            a = axis.astype(np.int64)
            plane = boxed.voxel[edge, a] + (d[rows, a] < 0)
            np.testing.assert_allclose(o[rows, a] + t * d[rows, a], plane, atol=1e-4)


@pytest.mark.parametrize("depth", [2, 4, 6])
def test_scalar_and_simd_kernels_agree(depth: int) -> None:
    """trace_rays (one ray per work-item) and trace_rays_simd (16 lanes) agree bit for bit."""
    rng = np.random.default_rng(20 + depth)
    n = 1 << depth
    ijk = clustered_voxels(rng, depth) if depth > 2 else random_voxels(rng, depth, 0.2)
    data = make_file(ijk, depth)
    parts = [RAY_KINDS[kind](rng, 1001, n) for kind in sorted(RAY_KINDS)]
    origins = np.concatenate([p[0] for p in parts])
    directions = np.concatenate([p[1] for p in parts])
    t_max = rng.uniform(0, 3 * n, len(origins))
    simd = trace.trace_grid(data, origins, directions, t_max, kernel="simd")
    scalar = trace.trace_grid(data, origins, directions, t_max, kernel="scalar")
    portable = trace.trace_grid(
        data, origins, directions, t_max, kernel="simd", options=("-DTRACE_NO_GATHER",)
    )
    # The payload as it is (-DTRACE_UNPACKED, what payloads of 2^24 words and more get).
    unpacked = trace.load_dag(data, packed=False)
    assert not unpacked.packed
    assert trace.load_dag(data).packed
    others = [scalar, portable]
    others.extend(
        trace.trace_grid(unpacked, origins, directions, t_max, kernel=kernel)
        for kernel in trace.KERNELS
    )
    others.append(
        trace.trace_grid(
            unpacked, origins, directions, t_max, kernel="simd", options=("-DTRACE_NO_GATHER",)
        )
    )
    for other in others:
        np.testing.assert_array_equal(simd.t, other.t)
        np.testing.assert_array_equal(simd.voxel, other.voxel)
        np.testing.assert_array_equal(simd.axis, other.axis)
    check(dense_grid(ijk, depth), origins, directions, scalar, t_max)
    with pytest.raises(ValueError, match="kernel must be one of"):
        trace.trace_grid(data, origins, directions, kernel="gpu")


def test_zero_direction_is_a_miss() -> None:
    depth = 3
    data = make_file(np.argwhere(np.ones((8, 8, 8), dtype=bool)), depth)
    hits = trace.trace_grid(data, [[4.5, 4.5, 4.5], [4.5, 4.5, 4.5]], [[0, 0, 0], [0, 0, 1]])
    assert np.isinf(hits.t[0])
    assert hits.voxel[0].tolist() == [-1, -1, -1]
    assert hits.t[1] == 0
    assert hits.voxel[1].tolist() == [4, 4, 4]


@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize(
    ("corrupt", "words"),
    [
        (lambda w: w.__setitem__(1, len(w) + 5), "past the payload"),  # root's first pointer
        (lambda w: w.__setitem__(1, len(w) - 1), "past the payload"),  # onto the last word
        (lambda w: w.__setitem__(0, w[0] | 0x100), "bits 8-31"),  # the root's mask
    ],
)
def test_wild_pointers_are_refused_before_the_kernels(
    packed: bool, corrupt: Callable[[NDArray[np.uint32]], None], words: str
) -> None:
    # A payload with a valid CRC but pointers out of bounds must never reach a kernel
    # (it would read outside the buffer).
    rng = np.random.default_rng(5)
    f = decode(make_file(random_voxels(rng, 5, 0.05), 5))
    bad = f.words.copy()
    corrupt(bad)
    with pytest.raises(ValueError, match=words):
        trace.load_dag(SvdagFile(header=f.header, words=bad, levels=f.levels), packed=packed)
