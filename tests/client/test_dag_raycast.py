"""DAG.raycast against a dense-grid Amanatides-Woo walk written here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from tests.client.client_helpers import dag_of, dda_reference, random_grid

ORIGIN = (1.5, -2.0, 0.25)
SIZE = 0.5


def _rays(
    rng: np.random.Generator, dense: NDArray[np.bool_]
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Ray families in voxel coordinates: name -> (origins (m, 3), directions (m, 3))."""
    n = dense.shape[0]
    m = 300

    def gauss(k: int) -> NDArray[np.float64]:
        return rng.normal(size=(k, 3))

    inside = rng.random((m, 3)) * n
    center = np.full(3, n / 2)
    g = gauss(m)
    far = center + 1.5 * n * g / np.linalg.norm(g, axis=1, keepdims=True)
    target = rng.random((m, 3)) * n
    axis = rng.integers(0, 3, m)
    sign = rng.choice([-1.0, 1.0], m)
    axis_dir = np.zeros((m, 3))
    axis_dir[np.arange(m), axis] = sign
    axis_origin = rng.random((m, 3)) * n
    # Half of the axis-parallel rays start outside, on the side they look towards the grid from.
    out = np.arange(m) < m // 2
    axis_origin[out, axis[out]] = np.where(sign[out] > 0, -3.3, n + 2.7)
    planar = gauss(m)
    planar[np.arange(m), rng.integers(0, 3, m)] = 0.0
    set_voxels = np.argwhere(dense)
    pick = set_voxels[rng.integers(0, len(set_voxels), m)]
    in_set = pick + 0.05 + 0.9 * rng.random((m, 3))
    return {
        "inside": (inside, gauss(m)),
        "outside_towards": (far, target - far),
        "outside_random": (far, gauss(m)),
        "axis_parallel": (axis_origin, axis_dir),
        "one_zero_component": (inside, planar),
        "from_set_voxel": (in_set, gauss(m)),
        "zero_direction": (inside[:20], np.zeros((20, 3))),
    }


@pytest.mark.parametrize(("depth", "fill"), [(2, 0.4), (4, 0.3), (5, 0.1), (6, 0.02)])
def test_raycast_agrees_with_dense_dda(depth: int, fill: float) -> None:
    rng = np.random.default_rng(depth * 101)
    dense = random_grid(rng, depth, fill)
    dense[0, 0, 0] = True  # never empty
    dag = dag_of(dense, ORIGIN, SIZE)
    n_ties = n_rays = n_hits = 0
    for name, (o_vox, d_vox) in _rays(rng, dense).items():
        t, voxel = dag.raycast(np.asarray(ORIGIN) + SIZE * o_vox, SIZE * d_vox)
        assert t.shape == (len(o_vox),)
        assert voxel.shape == (len(o_vox), 3)
        for i in range(len(o_vox)):
            t_ref, v_ref, tie = dda_reference(dense, o_vox[i], d_vox[i])
            n_rays += 1
            if tie:
                n_ties += 1
                continue
            assert tuple(voxel[i]) == v_ref, (name, i, o_vox[i], d_vox[i], t[i], t_ref)
            if math.isinf(t_ref):
                assert math.isinf(t[i])
            else:
                n_hits += 1
                assert t[i] == pytest.approx(t_ref, rel=1e-9, abs=1e-9), (name, i)
        if name == "from_set_voxel":
            assert np.all(t == 0.0)
            assert np.all(dense[tuple(voxel.T)])
        if name == "zero_direction":
            inside = dense[tuple(np.floor(o_vox).astype(int).T)]
            assert np.array_equal(t == 0.0, inside)
            assert np.all(np.isinf(t[~inside]))
    assert n_ties < 0.02 * n_rays
    assert n_hits > 0.2 * n_rays


def test_raycast_t_max() -> None:
    rng = np.random.default_rng(7)
    dense = random_grid(rng, 5, 0.1)
    dag = dag_of(dense)
    o = rng.random((400, 3)) * 32
    d = rng.normal(size=(400, 3))
    t_all, _ = dag.raycast(o, d)
    t_cut, v_cut = dag.raycast(o, d, t_max=3.0)
    near = t_all <= 3.0
    assert 0 < near.sum() < len(o)
    assert np.array_equal(t_cut[near], t_all[near])
    assert np.all(np.isinf(t_cut[~near]))
    assert np.all(v_cut[~near] == -1)
    for i in range(len(o)):
        _, v_ref, tie = dda_reference(dense, o[i], d[i], t_max=3.0)
        if not tie:
            assert tuple(v_cut[i]) == v_ref


def test_raycast_hit_point_is_on_the_hit_voxel() -> None:
    rng = np.random.default_rng(3)
    dense = random_grid(rng, 6, 0.05)
    dag = dag_of(dense, ORIGIN, SIZE)
    far = np.asarray(ORIGIN) + SIZE * (rng.random((500, 3)) * 64 - 40)
    d = np.asarray(ORIGIN) + SIZE * rng.random((500, 3)) * 64 - far
    t, voxel = dag.raycast(far, d)
    hit = np.isfinite(t)
    assert hit.sum() > 100
    p = dag.grid.to_voxel(far[hit] + t[hit, None] * d[hit])
    assert np.all(p >= voxel[hit] - 1e-9)
    assert np.all(p <= voxel[hit] + 1 + 1e-9)


def test_raycast_broadcasts_and_misses() -> None:
    dense = np.zeros((8, 8, 8), dtype=bool)
    dense[4, 4, 4] = True
    dag = dag_of(dense)
    t, voxel = dag.raycast([0.5, 4.5, 4.5], [[1, 0, 0], [-1, 0, 0], [0, 1, 0]])
    assert t.tolist() == [3.5, math.inf, math.inf]
    assert voxel.tolist() == [[4, 4, 4], [-1, -1, -1], [-1, -1, -1]]
    t, voxel = dag.raycast(
        [[-10, 4.5, 4.5], [np.nan, 1, 1], [20, 4.5, 4.5]], [[2, 0, 0], [1, 0, 0], [1, 0, 0]]
    )
    assert t.tolist() == [7.0, math.inf, math.inf]
    with pytest.raises(ValueError, match="shape"):
        dag.raycast(np.zeros((3, 2)), np.zeros((3, 2)))
    t, voxel = dag.raycast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert t.shape == (0,)
    assert voxel.shape == (0, 3)


def test_raycast_empty_grid() -> None:
    for depth in (2, 3, 6):
        n = 1 << depth
        dag = dag_of(np.zeros((n, n, n), dtype=bool))
        t, voxel = dag.raycast(np.full((5, 3), 0.5), np.eye(3)[[0, 1, 2, 0, 1]])
        assert np.all(np.isinf(t))
        assert np.all(voxel == -1)


def test_exact_ties_still_hit_a_set_voxel_on_the_ray() -> None:
    """Rays through voxel edges and corners: either neighbour is right; the hit must be real."""
    rng = np.random.default_rng(9)
    dense = random_grid(rng, 5, 0.2)
    dag = dag_of(dense)
    z = rng.integers(0, 32, 200) + 0.5
    o = np.stack([np.full(200, -2.0), rng.integers(-8, 8, 200).astype(float), z], axis=1)
    d = np.tile([1.0, 1.0, 0.0], (200, 1))
    t, voxel = dag.raycast(o, d)
    hit = np.isfinite(t)
    assert hit.sum() > 20
    assert np.all(dense[tuple(voxel[hit].T)])
    p = o[hit] + t[hit, None] * d[hit]
    assert np.all(p >= voxel[hit] - 1e-9)
    assert np.all(p <= voxel[hit] + 1 + 1e-9)
    for i in np.flatnonzero(~hit):
        # A miss: no set voxel has the ray through its interior.
        s = np.linspace(0, 60, 6001)[1:-1] + 1e-3
        q = np.floor(o[i] + s[:, None] * d[i]).astype(int)
        q = q[np.all((q >= 0) & (q < 32), axis=1)]
        assert not dense[tuple(q.T)].any()
