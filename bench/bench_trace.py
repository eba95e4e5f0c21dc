"""Benchmark of the OpenCL DAG tracer against Embree on the original triangles.

For each mesh and depth: 1024 x 1024 primary camera rays (the render camera) and
1,000,000 random incoherent rays aimed at the grid (the per-build test rays), the
same rays for both. Tracer: ``trace.trace_grid`` (host arrays in and out: copies
and kernel), after one warm-up call. Embree: embreex through trimesh's
``RayMeshIntersector.intersects_first``, first hit of the triangle mesh. Each figure
is the best of ``--repeat`` runs, the two taking turns. Builds are cached under
``build/bench-trace/``.

    .venv/bin/python bench/bench_trace.py [--meshes bunny sponza] [--depths 10 12]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from svdag_service.builder.mesh import load_triangles
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.tracer import render, testrays
from svdag_service.tracer import tracing as trace

from paths import MESHES as SHARED_MESHES
from paths import ROOT

MESHES = {
    "bunny": SHARED_MESHES / "stanford_bunny.obj",
    "sponza": SHARED_MESHES / "sponza_decimated.obj",
}
CACHE = ROOT / "build" / "bench-trace"


def best_of(repeat: int, *fns: Callable[[], Any]) -> list[tuple[float, Any]]:
    """The best time (seconds) and last result of each of ``fns``, run in turn
    ``repeat`` times (alternating, so that all of them meet the same machine)."""
    best, results = [np.inf] * len(fns), [None] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            start = time.perf_counter()
            results[i] = fn()
            best[i] = min(best[i], time.perf_counter() - start)
    return list(zip(best, results, strict=True))


def built(name: str, depth: int) -> bytes:
    path = CACHE / f"{name}-{depth}.svdag"
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        path.write_bytes(build_mesh(MESHES[name], BuildOptions(depth=depth)).data)
    return path.read_bytes()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    parser.add_argument("--depths", nargs="+", type=int, default=[10, 12])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--size", type=int, default=1024, help="camera image side, pixels")
    parser.add_argument("--random", type=int, default=1_000_000, help="random rays")
    args = parser.parse_args()

    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    print(
        f"{'mesh':8} {'depth':>5} {'rays':8} {'count':>9} {'svdag Mrays/s':>14} "
        f"{'embree Mrays/s':>15} {'ratio':>6} {'hit svdag':>9} {'hit mesh':>8}"
    )
    for name in args.meshes:
        tri = load_triangles(MESHES[name])
        mesh = trimesh.Trimesh(
            vertices=tri.reshape(-1, 3), faces=np.arange(3 * len(tri)).reshape(-1, 3), process=False
        )
        embree = RayMeshIntersector(mesh)
        for depth in args.depths:
            data = built(name, depth)
            dag = trace.load_dag(data)
            grid = dag.grid
            g_o, g_d = render.camera_rays(grid, args.size, args.size, 30.0, 20.0, 40.0)
            cam_mesh = (grid.to_mesh(g_o), g_d.astype(np.float64) * grid.voxel_size)
            rnd_mesh = testrays.make_rays(grid, args.random, seed=1)
            rnd_grid = grid.to_grid(*rnd_mesh)
            cases = [("camera", (g_o, g_d), cam_mesh), ("random", rnd_grid, rnd_mesh)]
            for kind, grid_rays, mesh_rays in cases:
                count = grid_rays[0].shape[0]
                trace.trace_grid(dag, grid_rays[0][:4096], grid_rays[1][:4096])  # warm up
                (t_dag, hits), (t_emb, first) = best_of(
                    args.repeat,
                    partial(trace.trace_grid, dag, *grid_rays),
                    partial(embree.intersects_first, *mesh_rays),
                )
                print(
                    f"{name:8} {depth:>5} {kind:8} {count:>9} {count / t_dag / 1e6:>14.2f} "
                    f"{count / t_emb / 1e6:>15.2f} {t_emb / t_dag:>6.2f} "
                    f"{np.isfinite(hits.t).mean():>9.3f} {(np.asarray(first) >= 0).mean():>8.3f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
