"""The compiled queries (svdag._fast): DAG.raycast's compiled walk against the numpy walk
(bit for bit) and the OpenCL tracer (trace_rays, float32), DAG.contains' compiled descent
against the numpy one, on random DAGs and random rays, mapped and in memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG, _fast
from svdag import _words as wq
from svdag_service.tracer import tracing as trace
from tests.client.client_helpers import dag_of, random_grid
from tests.trace.dda_reference import dda

pytestmark = pytest.mark.skipif(not _fast.available(), reason="numba is not installed")

ORIGIN = (1.5, -2.0, 0.25)
SIZE = 0.5
F64 = NDArray[np.float64]


def random_rays(rng: np.random.Generator, n: int, m: int) -> tuple[F64, F64]:
    """Grid-coordinate rays: from around the grid towards it, from inside, with a zero
    component, axis-parallel through voxel planes, and zero directions."""
    k = m // 5
    g = rng.normal(size=(k, 3))
    far = n / 2 + 1.5 * n * g / np.linalg.norm(g, axis=1, keepdims=True)
    towards = rng.uniform(-0.2 * n, 1.2 * n, (k, 3)) - far
    inside = rng.random((k, 3)) * n
    planar = rng.normal(size=(k, 3))
    planar[np.arange(k), rng.integers(0, 3, k)] = 0.0
    axis_o = np.floor(rng.uniform(-2, n + 2, (k, 3))) + rng.choice([0.0, 0.5], (k, 3))
    axis_d = np.zeros((k, 3))
    axis_d[np.arange(k), rng.integers(0, 3, k)] = rng.choice([-1.0, 1.0], k)
    origins = np.concatenate([far, inside, inside, axis_o, inside[:10]])
    directions = np.concatenate([towards, rng.normal(size=(k, 3)), planar, axis_d])
    return origins, np.concatenate([directions, np.zeros((10, 3))])


@pytest.fixture(params=[(3, 0.4), (5, 0.1), (7, 0.02)], ids=["d3", "d5", "d7"])
def scene(request: pytest.FixtureRequest) -> tuple[NDArray[np.bool_], DAG]:
    depth, fill = request.param
    dense = random_grid(np.random.default_rng(depth), depth, fill)
    dense[0, 0, 0] = True
    return dense, dag_of(dense, ORIGIN, SIZE)


def test_compiled_walk_equals_the_numpy_walk(
    scene: tuple[NDArray[np.bool_], DAG], tmp_path: Path
) -> None:
    _dense, memory = scene
    memory.save(tmp_path / "s.svdag")
    mapped = DAG.load(tmp_path / "s.svdag")
    n = memory.resolution
    o, d = random_rays(np.random.default_rng(n), n, 5000)
    o_mesh, d_mesh = np.asarray(ORIGIN) + SIZE * o, SIZE * d
    want = memory._raycast(o_mesh, d_mesh, np.inf, compiled=False)
    assert np.isfinite(want[0]).mean() > 0.2
    for dag in (memory, mapped):
        for t_max in (np.inf, 0.3 * n):
            t, v = dag._raycast(o_mesh, d_mesh, t_max, compiled=True)
            t_np, v_np = dag._raycast(o_mesh, d_mesh, t_max, compiled=False)
            assert np.array_equal(t, t_np)
            assert np.array_equal(v, v_np)
    # broadcasting: one origin, many directions, and a (2, k, 3) batch
    t, v = mapped._raycast(o_mesh[0], d_mesh, np.inf, compiled=True)
    assert np.array_equal(t, mapped._raycast(o_mesh[0], d_mesh, np.inf, compiled=False)[0])
    batch = (o_mesh[:4000].reshape(2, -1, 3), d_mesh[:4000].reshape(2, -1, 3))
    t, v = mapped._raycast(*batch, np.inf, compiled=True)
    assert t.shape == (2, 2000)
    assert v.shape == (2, 2000, 3)
    assert np.array_equal(t.reshape(-1), want[0][:4000])
    assert np.array_equal(v.reshape(-1, 3), want[1][:4000])


def test_compiled_walk_agrees_with_the_opencl_tracer(
    scene: tuple[NDArray[np.bool_], DAG],
) -> None:
    """On float32 rays (both read the same numbers), grid at the origin with unit voxels:
    the same voxel wherever the answer is not a tie, and t within float32 rounding (zero
    directions left out: the tracer calls them misses, the client a hit at t 0 in a set
    voxel)."""
    dense, _ = scene
    dag = dag_of(dense)
    n = dag.resolution
    o, d = random_rays(np.random.default_rng(n + 1), n, 5000)
    o, d = o[:-10], d[:-10]
    o, d = o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)
    t, v = dag._raycast(o, d, np.inf, compiled=True)
    t_cl, v_cl = trace.trace_rays(dag.to_bytes(), o, d)
    _t_ref, _v_ref, tie = dda(dense, o, d)
    assert tie.mean() < 0.3  # the axis-parallel rays in voxel planes
    clear = ~tie
    assert np.array_equal(v[clear], v_cl[clear])
    hit = clear & np.isfinite(t)
    assert hit.sum() > 0.2 * len(t)
    np.testing.assert_allclose(t_cl[hit], t[hit], rtol=1e-4, atol=1e-3)


def test_compiled_contains_equals_the_numpy_descent(
    scene: tuple[NDArray[np.bool_], DAG], tmp_path: Path
) -> None:
    dense, memory = scene
    memory.save(tmp_path / "s.svdag")
    mapped = DAG.load(tmp_path / "s.svdag")
    n = memory.resolution
    rng = np.random.default_rng(3)
    v = rng.integers(0, n, (20000, 3))
    src = mapped._src
    assert isinstance(src, wq.ArrayWords)
    want = wq.locate(src, mapped._lay, v)
    got = _fast.locate(src.array, mapped.depth, v)
    assert np.array_equal(got, want)
    p = np.asarray(ORIGIN) + SIZE * rng.uniform(-0.1 * n, 1.1 * n, (20000, 3))
    inside = dense[tuple(np.clip(np.floor((p - ORIGIN) / SIZE), 0, n - 1).astype(int).T)]
    inside &= np.all((p >= ORIGIN) & (p < np.asarray(ORIGIN) + SIZE * n), axis=1)
    assert np.array_equal(mapped.contains(p), inside)
    assert np.array_equal(memory.contains(p.reshape(100, 200, 3)), inside.reshape(100, 200))
