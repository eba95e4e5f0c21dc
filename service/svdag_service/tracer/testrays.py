"""Test rays for every build: trace many rays through the new DAG and check a sample
against an exact ray/triangle intersection of the original mesh.

A conservative voxelization sets every voxel a triangle touches, so along any ray
the first set voxel comes no later than the first triangle: a ray that hits the
mesh at ``t_mesh`` inside the grid must hit a voxel at ``t <= t_mesh`` (the voxel
holding that point is set), and a ray that misses every voxel misses the mesh
there. :func:`check_build` counts the sampled rays that break this.

The mesh side is Embree (``embreex``, through trimesh) when it is installed, and
trimesh's own ray/triangle test otherwise.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag.grid import Grid
from svdag_service.tracer import tracing as trace

DEFAULT_COUNT = 1_000_000
DEFAULT_SAMPLE = 10_000
# Slack of the check, in voxels: float32 grid coordinates in the tracer (about
# 2^-23 N) and Embree's float32 hit points, plus a fixed 0.01 voxel.
TOLERANCE_VOXELS = 0.01
RELATIVE_TOLERANCE = 1e-6


def make_rays(grid: Grid, count: int, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rays aimed at the grid, mesh coordinates.

    Origins are uniform on a sphere around the grid's centre, of radius the grid's
    circumradius times 1.5 (all outside the grid); each ray is aimed at a point
    uniform in the grid's box.

    Returns:
        origins: (count, 3) float64, mesh coordinates.
        directions: (count, 3) float64, unit length (so ``t`` is in mesh units).
    """
    rng = np.random.default_rng(seed)
    side = grid.size * grid.voxel_size
    lo = np.asarray(grid.origin, dtype=np.float64)
    centre = lo + side / 2
    g = rng.normal(size=(count, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    origins = centre + 1.5 * (np.sqrt(3.0) / 2 * side) * g
    targets = lo + side * rng.random((count, 3))
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return origins, directions


def mesh_first_hits(
    triangles: NDArray[np.float64], origins: NDArray[np.float64], directions: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The first ``t >= 0`` at which each ray meets a triangle.

    Args:
        triangles: (m, 3, 3) float64, mesh coordinates.
        origins: (n, 3) float64, mesh coordinates.
        directions: (n, 3) float64, unit length.

    Returns:
        (n,) float64, ``t`` in mesh units; ``inf`` for a miss.
    """
    import trimesh

    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    t_mesh = np.full(origins.shape[0], np.inf)
    if tri.shape[0] == 0 or origins.shape[0] == 0:
        return t_mesh
    mesh = trimesh.Trimesh(
        vertices=tri.reshape(-1, 3), faces=np.arange(3 * tri.shape[0]).reshape(-1, 3), process=False
    )
    intersector: Any
    try:
        from trimesh.ray import ray_pyembree

        intersector = ray_pyembree.RayMeshIntersector(mesh)
    except ImportError:  # no embreex on this platform
        from trimesh.ray import ray_triangle

        intersector = ray_triangle.RayMeshIntersector(mesh)  # type: ignore[no-untyped-call]
    _, index_ray, locations = intersector.intersects_id(
        origins, directions, multiple_hits=False, return_locations=True
    )
    index_ray = np.asarray(index_ray, dtype=np.int64)
    if index_ray.size:
        offset = np.asarray(locations, dtype=np.float64) - origins[index_ray]
        t = np.einsum("ij,ij->i", offset, directions[index_ray])
        np.minimum.at(t_mesh, index_ray, np.maximum(t, 0.0))
    return t_mesh


def check_build(
    svdag: trace.DagSource | trace.DeviceDag,
    triangles: NDArray[np.float64],
    count: int = DEFAULT_COUNT,
    sample: int = DEFAULT_SAMPLE,
    seed: int = 0,
) -> dict[str, Any]:
    """Trace ``count`` test rays through a DAG and check ``sample`` of them against the mesh.

    Args:
        svdag: the built ``.svdag`` (bytes, decoded file or device handle).
        triangles: (m, 3, 3) float64, the mesh it was built from, mesh coordinates.
        count: rays to trace (timed).
        sample: how many of them (the first ones; they are random) to check against
            the mesh; at most ``count``.
        seed: seed of the rays.

    Returns:
        The ``rays`` statistics: ``count``; ``seconds`` and ``mrays_per_s`` of tracing
        them (host-side mapping, transfers and kernel); ``hit_fraction`` (rays that hit
        a voxel); ``checked`` (sampled rays whose first mesh hit, if any, lies in the
        grid: the others cannot be judged from a first hit); ``violations`` (checked
        rays whose voxel hit comes after the mesh hit by more than the tolerance, or
        never: must be 0); ``median_gap_voxels``, the median of ``t_mesh - t`` over the
        checked rays that hit the mesh, in voxels (``None`` when there is none).
    """
    dag = trace.load_dag(svdag, trusted=True)  # a build of this project
    grid = dag.grid
    origins, directions = make_rays(grid, count, seed)
    start = time.perf_counter()
    hits = trace.trace(dag, origins, directions)
    seconds = time.perf_counter() - start
    t_vox = hits.t.astype(np.float64)

    m = min(sample, count)
    o, d, t = origins[:m], directions[:m], t_vox[:m]
    t_mesh = mesh_first_hits(triangles, o, d)
    side = grid.size * grid.voxel_size
    lo = np.asarray(grid.origin, dtype=np.float64)
    slack = (TOLERANCE_VOXELS + RELATIVE_TOLERANCE * 4 * grid.size) * grid.voxel_size  # mesh units
    mesh_hit = np.isfinite(t_mesh)
    point = o + np.where(mesh_hit, t_mesh, 0.0)[:, None] * d
    in_grid = np.all((point >= lo - slack) & (point <= lo + side + slack), axis=1)
    checked = ~mesh_hit | in_grid
    late = mesh_hit & in_grid & ~(t <= t_mesh + slack)
    both = mesh_hit & in_grid & np.isfinite(t)
    gap = (t_mesh[both] - t[both]) / grid.voxel_size
    return {
        "count": int(count),
        "seconds": float(seconds),
        "mrays_per_s": float(count / seconds / 1e6) if seconds > 0 else 0.0,
        "hit_fraction": float(np.isfinite(t_vox).mean()) if count else 0.0,
        "checked": int(checked.sum()),
        "violations": int(late.sum()),
        "median_gap_voxels": float(np.median(gap)) if gap.size else None,
    }
