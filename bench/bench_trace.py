"""Benchmark of the OpenCL DAG tracer against Embree on the original triangles.

For each mesh and depth: 1024 x 1024 primary camera rays (the render camera) and
1,000,000 random incoherent rays aimed at the grid (the per-build test rays), the
same rays for both. Tracer: ``trace.trace_grid`` (host arrays in and out: copies
and kernel), after one warm-up call. Embree: embreex through trimesh's
``RayMeshIntersector.intersects_first``, first hit of the triangle mesh. Each figure
is the best of ``--repeat`` runs, the two taking turns. Builds are cached under
``build/bench-trace/``.

``--colors``: the tracer with the hit voxels' colours returned (the index walk and the
SVCC decode in the kernel, ``trace_grid(..., colors=True)``) against without, on the
same DAG and the same rays, taking turns; default depths 10 to 13. Rays/s are the
best of ``--repeat`` turns; "slower" is the median over the turns of the time with
colours over the time without (steadier than the ratio of the bests on a busy
machine). The colours are a procedural texture of the voxel's position (smooth
gradients, stripes and a checker of 8-voxel cells), encoded at ``--color-error`` by
the builder's encoder (``ColorEncoder``); the streams are cached beside the builds.

``--ssvdag``: the SSVDAG tracer (``trace_ssvdag.cl``) on the SSVDAG of each build
(``svdag_service.builder.ssvdag_encode.symmetric_file``, cached beside the builds)
against the plain tracer on the plain DAG, the same rays taking turns, hits checked
equal; default depths 10 to 13. Figures as ``--colors``' (best turns' rays/s, median
slowdowns of wall and CPU time), with the payload bytes of both.

``--ssvdag --colors``: the colours on the SSVDAG tracer (the index walk through the
mirrors): per mesh, depth and kind of rays, taking turns, the plain DAG with colours,
the SSVDAG without and the SSVDAG with; "slower" is the SSVDAG's colours over its
rays without, "vs plain" the SSVDAG with colours over the plain DAG with (medians
over the turns), colours and hits checked equal.

    .venv/bin/python bench/bench_trace.py [--meshes bunny sponza] [--depths 10 12]
    .venv/bin/python bench/bench_trace.py --colors [--depths 10 11 12 13]
    .venv/bin/python bench/bench_trace.py --ssvdag [--depths 10 11 12 13]
    .venv/bin/python bench/bench_trace.py --ssvdag --colors [--depths 10 11 12 13]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import DAG
from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.builder.color_encode import ColorEncoder
from svdag_service.builder.mesh import load_triangles
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.ssvdag_encode import symmetric_file
from svdag_service.tracer import render, testrays
from svdag_service.tracer import tracing as trace

from paths import MESHES as SHARED_MESHES
from paths import ROOT

MESHES = {
    "bunny": SHARED_MESHES / "stanford_bunny.obj",
    "sponza": SHARED_MESHES / "sponza_decimated.obj",
}
CACHE = ROOT / "build" / "bench-trace"

Rays = tuple[NDArray[np.floating[Any]], NDArray[np.floating[Any]]]
"""(n, 3) origins and (n, 3) directions, grid coordinates."""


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


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def texture(ijk: NDArray[np.int64], size: int) -> NDArray[np.uint8]:
    """(n, 3) uint8 sRGB of voxels ``ijk`` (n, 3) of a ``size`` grid: gradients, stripes
    of 24 voxels and a checker of 8-voxel cells."""
    p = ijk.astype(np.float64) / size
    stripe = ((ijk[:, 0] + ijk[:, 1] // 2) // 24) % 3
    checker = ((ijk >> 3).sum(axis=1) & 1) * 40.0
    r = 128 + 90 * np.sin(2 * np.pi * (p[:, 0] + 0.5 * p[:, 1])) + 30 * (stripe == 0)
    g = 120 + 80 * np.sin(2 * np.pi * (1.5 * p[:, 1] - p[:, 2]) + 1.0) + checker
    b = 110 + 70 * np.cos(2 * np.pi * (p[:, 2] + p[:, 0])) + 40 * (stripe == 2)
    rgb: NDArray[np.uint8] = np.clip(np.rint(np.stack([r, g, b], axis=1)), 0, 255).astype(np.uint8)
    return rgb


def colored(name: str, depth: int, error: int) -> tuple[bytes, bytes]:
    """The build of a mesh and the colour stream of :func:`texture` on its voxels."""
    data = built(name, depth)
    path = CACHE / f"{name}-{depth}-e{error}.svcc"
    if not path.exists():
        encoder = ColorEncoder(error)
        for ijk in DAG(data).iter_voxels():  # (in the depth-first order of the colours)
            encoder.add(texture(ijk, 1 << depth))
        path.write_bytes(encoder.finish())
    return data, path.read_bytes()


def ray_cases(grid: Grid, size: int, random: int) -> list[tuple[str, Rays]]:
    """The colour benchmark's rays in grid coordinates: ``size`` x ``size`` camera rays
    (the render camera) and ``random`` random rays aimed at the grid, as
    ``(kind, (origins, directions))``."""
    return [
        ("camera", render.camera_rays(grid, size, size, 30.0, 20.0, 40.0)),
        ("random", grid.to_grid(*testrays.make_rays(grid, random, seed=1))),
    ]


@dataclass(frozen=True)
class ColorRays:
    """One ray set traced without and with colours, taking turns (:func:`color_rays`).

    Attributes:
        plain, color: the best turn's seconds of wall time, without and with colours.
        slower: the median over the turns of (wall time with / without) - 1.
        cpu_plain, cpu_color, cpu_slower: the same of this process's CPU time (all its
            threads: steadier than the wall on a machine that others load).
        hit: the fraction of the rays that hit.
    """

    plain: float
    color: float
    slower: float
    cpu_plain: float
    cpu_color: float
    cpu_slower: float
    hit: float


def _timed(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """Seconds of wall and CPU time ``fn`` took, and its result."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - wall, time.process_time() - cpu, out


def color_rays(
    dag: trace.DeviceDag,
    origins: NDArray[np.floating[Any]],
    directions: NDArray[np.floating[Any]],
    repeat: int,
) -> ColorRays:
    """The same rays traced without and with colours, taking turns ``repeat`` times (each
    warmed up first), the hit voxels checked alike."""
    for with_colors in (False, True):  # warm up (and build) both
        trace.trace_grid(dag, origins[:4096], directions[:4096], colors=with_colors)
    turns = [
        [
            _timed(partial(trace.trace_grid, dag, origins, directions, colors=with_colors))
            for with_colors in (False, True)
        ]
        for _ in range(repeat)
    ]
    (*_, plain), (*_, with_color) = turns[-1]
    np.testing.assert_array_equal(plain.voxel, with_color.voxel)
    return _turn_figures(turns, hit=float(np.isfinite(plain.t).mean()))


def _turn_figures(turns: list[list[Any]], hit: float) -> ColorRays:
    """:class:`ColorRays` of turns of two timed runs ``[(wall, cpu, result), ...]``: the
    best times of each side and the median ratio of the second's to the first's."""
    wall = np.array([[a[0], b[0]] for a, b in turns])
    cpu = np.maximum(np.array([[a[1], b[1]] for a, b in turns]), 1e-9)
    return ColorRays(
        plain=float(wall[:, 0].min()),
        color=float(wall[:, 1].min()),
        slower=float(np.median(wall[:, 1] / wall[:, 0])) - 1,
        cpu_plain=float(cpu[:, 0].min()),
        cpu_color=float(cpu[:, 1].min()),
        cpu_slower=float(np.median(cpu[:, 1] / cpu[:, 0])) - 1,
        hit=hit,
    )


def ssvdag_of(name: str, depth: int) -> tuple[bytes, bytes]:
    """The build of a mesh and the SSVDAG file of the same voxels (cached)."""
    data = built(name, depth)
    path = CACHE / f"{name}-{depth}.ssvdag.svdag"
    if not path.exists():
        f = svdag_format.decode(data)
        grid = Grid.from_header(f.header)
        _, ssvdag = symmetric_file(svdag_format.to_nodes(f), grid, {"stats": f.header["stats"]})
        path.write_bytes(ssvdag)
    return data, path.read_bytes()


def pair_rays(
    dags: tuple[trace.DeviceDag, trace.DeviceDag],
    origins: NDArray[np.floating[Any]],
    directions: NDArray[np.floating[Any]],
    repeat: int,
) -> ColorRays:
    """The same rays through two DAGs of the same voxels, taking turns ``repeat`` times
    (each warmed up first), their hits checked equal; :class:`ColorRays`' figures with
    ``plain`` the first DAG's and ``color`` the second's."""
    for dag in dags:
        trace.trace_grid(dag, origins[:4096], directions[:4096])
    turns = [
        [_timed(partial(trace.trace_grid, dag, origins, directions)) for dag in dags]
        for _ in range(repeat)
    ]
    (*_, first), (*_, second) = turns[-1]
    np.testing.assert_array_equal(first.t, second.t)
    np.testing.assert_array_equal(first.voxel, second.voxel)
    return _turn_figures(turns, hit=float(np.isfinite(first.t).mean()))


def bench_ssvdag(args: argparse.Namespace) -> None:
    """Rays/s of the SSVDAG tracer against the plain one, same voxels and rays."""
    print(f"CPU: {cpu_name()}; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(
        f"{'mesh':8} {'depth':>5} {'rays':8} {'count':>9} {'hit':>6} {'ss/plain bytes':>14} "
        f"{'plain Mrays/s':>13} {'ssvdag Mrays/s':>14} {'slower':>7} {'cpu slower':>10}"
    )
    for name in args.meshes:
        for depth in args.depths:
            data, ssvdag = ssvdag_of(name, depth)
            dags = trace.load_dag(data), trace.load_dag(ssvdag)
            ratio = dags[1].payload_words / max(dags[0].payload_words, 1)
            for kind, (o, d) in ray_cases(dags[0].grid, args.size, args.random):
                r = pair_rays(dags, o, d, args.repeat)
                count = o.shape[0]
                print(
                    f"{name:8} {depth:>5} {kind:8} {count:>9} {r.hit:>6.3f} {ratio:>14.3f} "
                    f"{count / r.plain / 1e6:>13.2f} {count / r.color / 1e6:>14.2f} "
                    f"{100 * r.slower:>6.1f}% {100 * r.cpu_slower:>9.1f}%",
                    flush=True,
                )


def bench_colors(args: argparse.Namespace) -> None:
    """Rays/s with colours against without, same DAG and rays (see the docstring)."""
    print(f"CPU: {cpu_name()}; colours at E = {args.color_error}")
    print(
        f"{'mesh':8} {'depth':>5} {'rays':8} {'count':>9} {'hit':>6} {'bits/vox':>8} "
        f"{'plain Mrays/s':>13} {'colour Mrays/s':>14} {'slower':>7}"
    )
    for name in args.meshes:
        for depth in args.depths:
            data, stream = colored(name, depth, args.color_error)
            dag = trace.load_dag(data, colors=stream)
            for kind, (o, d) in ray_cases(dag.grid, args.size, args.random):
                r = color_rays(dag, o, d, args.repeat)
                count = o.shape[0]
                print(
                    f"{name:8} {depth:>5} {kind:8} {count:>9} {r.hit:>6.3f} "
                    f"{8 * len(stream) / max(dag.voxels, 1):>8.2f} {count / r.plain / 1e6:>13.2f} "
                    f"{count / r.color / 1e6:>14.2f} {100 * r.slower:>6.1f}%",
                    flush=True,
                )


def bench_ssvdag_colors(args: argparse.Namespace) -> None:
    """Rays/s of the SSVDAG tracer with colours against without, and against the plain
    tracer with colours (see the docstring)."""
    print(f"CPU: {cpu_name()}; colours at E = {args.color_error}")
    print(
        f"{'mesh':8} {'depth':>5} {'rays':8} {'count':>9} {'hit':>6} {'plain+c Mr/s':>12} "
        f"{'ss Mr/s':>8} {'ss+c Mr/s':>9} {'slower':>7} {'vs plain':>8}"
    )
    for name in args.meshes:
        for depth in args.depths:
            data, ssvdag = ssvdag_of(name, depth)
            _, stream = colored(name, depth, args.color_error)
            plain, sym = (trace.load_dag(d, colors=stream) for d in (data, ssvdag))
            runs = [(plain, True), (sym, False), (sym, True)]
            for kind, (o, d) in ray_cases(plain.grid, args.size, args.random):
                for dag, with_colors in runs:  # warm up (and build) each
                    trace.trace_grid(dag, o[:4096], d[:4096], colors=with_colors)
                turns = [
                    [_timed(partial(trace.trace_grid, g, o, d, colors=c))[0] for g, c in runs]
                    for _ in range(args.repeat)
                ]
                want = trace.trace_grid(plain, o, d, colors=True)
                got = trace.trace_grid(sym, o, d, colors=True)
                np.testing.assert_array_equal(got.voxel, want.voxel)
                np.testing.assert_array_equal(got.color, want.color)
                wall = np.array(turns)
                best = wall.min(axis=0)
                slower = float(np.median(wall[:, 2] / wall[:, 1])) - 1
                vs_plain = float(np.median(wall[:, 2] / wall[:, 0])) - 1
                count = o.shape[0]
                print(
                    f"{name:8} {depth:>5} {kind:8} {count:>9} {np.isfinite(want.t).mean():>6.3f} "
                    f"{count / best[0] / 1e6:>12.2f} {count / best[1] / 1e6:>8.2f} "
                    f"{count / best[2] / 1e6:>9.2f} {100 * slower:>6.1f}% {100 * vs_plain:>7.1f}%",
                    flush=True,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", nargs="+", default=list(MESHES), choices=list(MESHES))
    parser.add_argument("--depths", nargs="+", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--size", type=int, default=1024, help="camera image side, pixels")
    parser.add_argument("--random", type=int, default=1_000_000, help="random rays")
    parser.add_argument("--colors", action="store_true", help="with colours against without")
    parser.add_argument("--color-error", type=int, default=4, help="the stream's E")
    parser.add_argument("--ssvdag", action="store_true", help="SSVDAG tracer against plain")
    args = parser.parse_args()
    if args.ssvdag and args.colors:
        args.depths = args.depths or [10, 11, 12, 13]
        bench_ssvdag_colors(args)
        return
    if args.ssvdag:
        args.depths = args.depths or [10, 11, 12, 13]
        bench_ssvdag(args)
        return
    if args.colors:
        args.depths = args.depths or [10, 11, 12, 13]
        bench_colors(args)
        return
    args.depths = args.depths or [10, 12]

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
