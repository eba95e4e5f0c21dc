"""Depth-first voxel order: keys, subtree counts and indices against a recursive walk."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag.voxel_order import depth_first_index, depth_first_key, subtree_counts
from svdag_service.builder.reduce import dag_from_voxels

from .client_helpers import random_grid


def _walk(dense: NDArray[np.bool_], lo: tuple[int, int, int], size: int) -> list[tuple[int, ...]]:
    """Set voxels of the cube at ``lo``, in depth-first order (children by c, leaves by bit)."""
    if size == 4:
        x0, y0, z0 = lo
        return [
            (x0 + x, y0 + y, z0 + z)
            for bit in range(64)
            for x, y, z in [(bit & 3, (bit >> 2) & 3, bit >> 4)]
            if dense[x0 + x, y0 + y, z0 + z]
        ]
    half = size // 2
    out: list[tuple[int, ...]] = []
    for c in range(8):
        child = (lo[0] + half * (c & 1), lo[1] + half * ((c >> 1) & 1), lo[2] + half * (c >> 2))
        out += _walk(dense, child, half)
    return out


@pytest.mark.parametrize(
    ("depth", "fill", "seed"), [(2, 0.3, 0), (3, 0.5, 1), (5, 0.2, 2), (6, 0.05, 3)]
)
def test_order_matches_a_recursive_walk(depth: int, fill: float, seed: int) -> None:
    dense = random_grid(np.random.default_rng(seed), depth, fill)
    order = np.array(_walk(dense, (0, 0, 0), 1 << depth), dtype=np.int64).reshape(-1, 3)
    voxels = np.argwhere(dense)
    dag = dag_from_voxels(voxels, depth)

    by_key = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
    np.testing.assert_array_equal(by_key, order)
    np.testing.assert_array_equal(depth_first_index(dag, order), np.arange(len(order)))
    assert int(subtree_counts(dag)[0][0]) == len(order)


def test_unset_voxels_get_minus_one() -> None:
    dense = random_grid(np.random.default_rng(7), 5, 0.3)
    dag = dag_from_voxels(np.argwhere(dense), 5)
    empty = np.argwhere(~dense)
    assert (depth_first_index(dag, empty) == -1).all()


def test_empty_grid() -> None:
    dag = dag_from_voxels(np.zeros((0, 3), dtype=np.int64), 4)
    assert (depth_first_index(dag, np.array([[1, 2, 3]])) == -1).all()
    assert int(subtree_counts(dag)[0][0]) == 0


def test_key_refuses_deep_grids() -> None:
    with pytest.raises(ValueError, match="depth 21"):
        depth_first_key(np.zeros((1, 3), dtype=np.int64), 21)
