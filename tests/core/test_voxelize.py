"""The OpenCL voxelizer against the float64 separating-axis reference."""

from __future__ import annotations

import numpy as np
import pytest
from svdag_opencl.device import Device

from svdag_service.builder.mesh import load_triangles
from svdag_service.builder.pipeline import grid_for
from svdag_service.builder.voxelize import to_grid
from tests.paths import MESHES

from .conftest import voxel_set
from .reference import voxelize_reference


def check(device: Device, tri: np.ndarray, depth: int, brick_depth: int = 10) -> int:
    got = voxel_set(device, tri, depth, brick_depth)
    sure, maybe = voxelize_reference(tri, depth)
    missing = sure - got
    extra = got - sure - maybe
    assert not missing, f"{len(missing)} voxels not set, e.g. {sorted(missing)[:5]}"
    assert not extra, f"{len(extra)} voxels set wrongly, e.g. {sorted(extra)[:5]}"
    return len(got)


def random_triangles(rng: np.random.Generator, n: int, size: float, scale: float) -> np.ndarray:
    centres = rng.uniform(0, size, (n, 1, 3))
    return centres + rng.normal(0, scale, (n, 3, 3))


@pytest.mark.parametrize("scale", [0.05, 0.7, 3.0, 12.0])
def test_random_triangles_match_reference(device: Device, scale: float) -> None:
    rng = np.random.default_rng(int(scale * 100))
    tri = random_triangles(rng, 150 if scale < 10 else 40, 32.0, scale)
    assert check(device, tri, 5) > 0


def test_bricks_match_reference(device: Device) -> None:
    rng = np.random.default_rng(7)
    tri = random_triangles(rng, 60, 32.0, 6.0)
    assert check(device, tri, 5, brick_depth=3) > 0


def test_tiny_triangles_set_their_voxel(device: Device) -> None:
    rng = np.random.default_rng(3)
    centres = rng.uniform(0.2, 15.8, (200, 1, 3))
    tri = centres + rng.normal(0, 1e-3, (200, 3, 3))
    got = voxel_set(device, tri, 4)
    inside = {tuple(c) for c in np.floor(centres[:, 0]).astype(int).tolist()}
    assert inside <= got
    check(device, tri, 4)


def test_degenerate_triangles(device: Device) -> None:
    point = np.array([[[3.5, 4.5, 5.5]] * 3])
    segment = np.array([[[1.5, 1.5, 1.5], [9.5, 5.5, 2.5], [5.5, 3.5, 2.0]]])  # collinear
    sliver = np.array([[[0.2, 0.3, 0.4], [12.7, 11.1, 9.3], [12.7, 11.1, 9.3 + 1e-12]]])
    tri = np.concatenate([point, segment, sliver])
    got = voxel_set(device, tri, 4)
    assert (3, 4, 5) in got
    assert not any(np.isnan(tri).any() for _ in [0])
    check(device, tri, 4)


def test_axis_aligned_triangle_on_a_face_sets_both_layers(device: Device) -> None:
    tri = np.array([[[1.0, 1.0, 4.0], [7.0, 1.0, 4.0], [1.0, 7.0, 4.0]]])
    got = voxel_set(device, tri, 4)
    zs = {v[2] for v in got}
    assert zs == {3, 4}
    assert (2, 2, 3) in got
    assert (2, 2, 4) in got


def test_geometry_on_the_outer_faces_sets_the_outer_layer(device: Device) -> None:
    n = 16.0
    tri = np.array(
        [
            [[0.0, 2.0, 2.0], [0.0, 6.0, 2.0], [0.0, 2.0, 6.0]],  # on x = 0
            [[n, 2.0, 2.0], [n, 6.0, 2.0], [n, 2.0, 6.0]],  # on x = N
        ]
    )
    got = voxel_set(device, tri, 4)
    assert {v[0] for v in got} == {0, 15}


def test_clipping_to_the_grid(device: Device) -> None:
    tri = np.array([[[-40.0, -40.0, 3.3], [60.0, -40.0, 3.3], [-40.0, 60.0, 3.7]]])
    got = voxel_set(device, tri, 4)
    assert all(0 <= c < 16 for v in got for c in v)
    check(device, tri, 4)


@pytest.mark.parametrize(
    "name", ["stanford_bunny.obj", "fandisk.obj", "adis16480.stl", "teapot.obj", "suzanne.obj"]
)
def test_real_meshes_match_reference(device: Device, name: str) -> None:
    triangles = load_triangles(MESHES / name)
    depth = 5
    grid = grid_for(triangles, depth)
    tri = to_grid(triangles, np.asarray(grid.origin), grid.voxel_size)
    if name == "stanford_bunny.obj":
        tri = tri[::7]  # keep the reference quick
    check(device, tri, depth)


def test_far_from_origin_mesh_voxelizes_like_the_original(device: Device) -> None:
    triangles = load_triangles(MESHES / "suzanne.obj")
    far = triangles + np.array([1.0e5, -2.0e5, 3.0e5])
    depth = 7
    near_grid, far_grid = grid_for(triangles, depth), grid_for(far, depth)
    near = voxel_set(
        device, to_grid(triangles, np.asarray(near_grid.origin), near_grid.voxel_size), depth
    )
    away = voxel_set(device, to_grid(far, np.asarray(far_grid.origin), far_grid.voxel_size), depth)
    differ = near ^ away
    assert len(differ) <= len(near) * 1e-3, f"{len(differ)} of {len(near)} voxels differ"


def test_brick_boundaries(device: Device) -> None:
    """Triangles spanning many bricks, lying on brick faces, tiny at brick corners."""
    rng = np.random.default_rng(11)
    spanning = np.array([[[0.3, 0.2, 0.7], [31.6, 2.5, 30.1], [4.1, 31.2, 15.3]]])
    on_faces = np.array(
        [
            [[8.0, 1.0, 1.0], [8.0, 30.0, 3.0], [8.0, 5.0, 29.0]],  # the plane x = 8
            [[2.0, 16.0, 2.0], [29.0, 16.0, 7.0], [13.0, 16.0, 30.0]],  # the plane y = 16
            [[8.0, 8.0, 1.0], [8.0, 8.0, 30.0], [8.0, 8.5, 12.0]],  # along an edge
        ]
    )
    corners = np.array([[8.0, 8.0, 8.0], [16.0, 24.0, 8.0], [24.0, 24.0, 24.0]])
    tiny = corners[:, None, :] + rng.normal(0, 0.01, (3, 3, 3))
    tri = np.concatenate([spanning, on_faces, tiny])
    for brick_depth in (3, 4, 5):
        check(device, tri, 5, brick_depth=brick_depth)
    assert voxel_set(device, tri, 5, 3) == voxel_set(device, tri, 5, 5)
