"""The colour benchmark of issue 14 (``make bench-colors``): what colours cost a build, how
small they store, and what they cost a ray, on the colour scenes of ``bench/color_scenes.py``
(a textured sphere with a detailed procedural image, a Sponza-like box room of several
materials, a vertex-coloured scan) at ``--depths`` (default 8 to 13; ``--quick``: 8 to 10).

For each scene and depth:

- *build*: the builder's public entry (:func:`~svdag_service.builder.pipeline.build_mesh`,
  what ``svdag build [--colors]`` runs) without and with colours (at ``--build-error``,
  the CLI's default 0), seconds of wall time and of this process's CPU time (all its
  threads and children: the figure that depends least on the other load of the machine),
  split as the build's statistics split it: load, voxelize (with colours: the geometry and
  the colour sampling, ``colors.sample_seconds`` of it), reduce, write, and the encoder's
  ``colors.encode_seconds`` (on the main thread, beside the voxelization). Each scene is
  built once at a small depth first (the kernels' compilation stays out of the figures).
- *bits*: bits per voxel of the whole colour stream (header and tables included) of the
  builder's encoder (the Dolonius/HashDAG-style block encoder) on the build's lossless
  colours at ``E`` = ``--errors``, beside a plain RGB8 array (24) and a palette
  (``ceil(log2(unique))`` bits a voxel plus 24 an entry); the encoder's seconds, wall and
  CPU (at ``--build-error``: the colour build's own stream and ``encode_seconds``); PSNR
  in dB of the stored colours against the lossless ones over every channel of
  ``--psnr-voxels`` voxels (all of them, or a uniform sample), each checked within ``E``.
- *rays*: ``--size`` squared camera rays and ``--random`` random rays traced without and
  with the colour returned (``bench_trace.color_rays``: the turns alternate; rays/s of the
  best turn, of wall and of CPU time; "slower": the median over the turns) on the DAG
  with its stream at each of ``--ray-errors``.

A table per scene, then a summary against the issue's goals: colours add at most 50 % to
the build's time; at most 2 bits a voxel at ``E = 8`` on the textured meshes; rays with
colours at most 15 % slower. ``--budget`` seconds bound the run: a depth whose estimate
(four times the last depth's time) would end past its scene's share is skipped, and said so.

    .venv/bin/python bench/bench_colors.py [--scenes textured_sphere box_room ...]
        [--depths 8 9 10 11 12 13 | --quick] [--errors 0 4 8] [--build-error 0]
        [--ray-errors 0 8] [--size 512] [--random 500000] [--repeat 3]
        [--psnr-voxels 1000000] [--budget 3600]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import bench_colors_codec as codec
import color_scenes
import numpy as np
from bench_trace import ColorRays, color_rays, ray_cases
from numpy.typing import NDArray

from svdag_service.builder.pipeline import BuildOptions, BuildResult, build_mesh
from svdag_service.tracer import tracing as trace

GOAL_BUILD = 0.50
"""Colours add at most this share to the build's time."""
GOAL_BITS = 2.0
"""At most these bits a voxel at ``E = GOAL_ERROR`` on the textured meshes."""
GOAL_ERROR = 8
GOAL_RAYS = 0.15
"""Rays with colours at most this much slower."""
TEXTURED = ("textured_sphere", "box_room")
"""The scenes the bits goal is about (the textured meshes)."""


# --- measuring ------------------------------------------------------------------------


def cpu_seconds() -> float:
    """CPU seconds of this process (all threads) and its waited-for children so far."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@dataclass
class Build:
    """One build: seconds of wall and CPU time, and its result."""

    wall: float
    cpu: float
    result: BuildResult

    def timing(self, name: str) -> float:
        """A stage's seconds from the build's statistics (``timings``, or ``colors``'
        ``*_seconds``)."""
        if name in ("sample", "encode"):
            return float(self.result.stats["colors"][f"{name}_seconds"])
        return float(self.result.stats["timings"][name])


def build(data: bytes, kind: str, options: BuildOptions) -> Build:
    """:func:`build_mesh` of the scene file ``data`` (its lossless colours kept)."""
    wall, cpu = time.perf_counter(), cpu_seconds()
    result = build_mesh(data, options, file_type=kind, keep_voxel_colors=options.colors)
    return Build(time.perf_counter() - wall, cpu_seconds() - cpu, result)


@dataclass
class Coded:
    """The colour stream at one ``E``: bits a voxel, PSNR (dB), encoder seconds."""

    stream: bytes
    bits: float
    psnr: float
    wall: float
    cpu: float


Sample = NDArray[np.int64] | None
"""Sorted voxel indices the stored colours are checked on (None: every voxel)."""


def coded(rgb: NDArray[np.uint8], error: int, sample: Sample) -> Coded:
    """The builder's encoder on the lossless colours ``rgb`` (n, 3) at ``error``, checked
    on the voxels ``sample`` (None: all)."""
    stream, wall, cpu = codec.builder_encode(rgb, error)
    quality = codec.checked(rgb, stream, error, sample)
    return Coded(stream, 8 * len(stream) / max(len(rgb), 1), quality, wall, cpu)


@dataclass
class Rays:
    """One ray set without and with colours at one ``E`` (``bench_trace.color_rays``)."""

    kind: str
    error: int
    count: int
    figures: ColorRays


def rays(plain: BuildResult, stream: bytes, error: int, args: argparse.Namespace) -> list[Rays]:
    """Camera and random rays on the plain build's DAG with the colour ``stream``."""
    dag = trace.load_dag(plain.data, colors=stream, trusted=True)
    return [
        Rays(kind, error, o.shape[0], color_rays(dag, o, d, args.repeat))
        for kind, (o, d) in ray_cases(dag.grid, args.size, args.random)
    ]


@dataclass
class Depth:
    """Every figure of one scene at one depth."""

    depth: int
    voxels: int
    plain: Build
    colour: Build
    palette: float
    coded: dict[int, Coded] = field(default_factory=dict)
    rays: list[Rays] = field(default_factory=list)
    seconds: float = 0.0  # wall time all this took

    def overhead(self, which: str) -> float:
        """What colours add to the build: the share of more ``wall`` or ``cpu`` time."""
        before, after = getattr(self.plain, which), getattr(self.colour, which)
        return float(after / before - 1)


def progress(message: str) -> None:
    """A progress line on stderr, with the time of day."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def measure(data: bytes, kind: str, depth: int, args: argparse.Namespace) -> Depth:
    """Every figure of one scene file at one depth (see the module's docstring)."""
    start = time.perf_counter()
    plain = build(data, kind, BuildOptions(depth=depth))
    progress(f"  plain build {plain.wall:.1f} s wall, {plain.cpu:.1f} s CPU")
    colour = build(data, kind, BuildOptions(depth=depth, colors=True, color_error=args.build_error))
    rgb = colour.result.voxel_colors
    assert rgb is not None
    assert len(rgb) == plain.result.stats["voxels"], (len(rgb), plain.result.stats["voxels"])
    progress(f"  colour build {colour.wall:.1f} s wall, {colour.cpu:.1f} s CPU; {len(rgb)} voxels")
    figures = Depth(depth, len(rgb), plain, colour, codec.palette_bits(rgb))
    sample = _sample(len(rgb), args.psnr_voxels, depth)
    for error in sorted({*args.errors, *args.ray_errors}):
        if error == args.build_error and colour.result.colors is not None:
            c = _built(colour, rgb, error, sample)
        else:
            c = coded(rgb, error, sample)
        figures.coded[error] = c
        progress(
            f"  E={error}: {c.bits:.2f} bits/voxel, encoded in {c.wall:.1f} s ({c.cpu:.1f} CPU)"
        )
    for error in args.ray_errors:
        figures.rays += rays(plain.result, figures.coded[error].stream, error, args)
    figures.seconds = time.perf_counter() - start
    return figures


def _sample(count: int, most: int, seed: int) -> NDArray[np.int64] | None:
    """Sorted distinct voxel indices, about ``most`` of ``0 .. count - 1`` uniformly (None:
    ``count <= most``, every voxel)."""
    if count <= most:
        return None
    picks = np.random.default_rng(seed).integers(0, count, most, dtype=np.int64)
    out: NDArray[np.int64] = np.unique(picks)
    return out


def _built(colour: Build, rgb: NDArray[np.uint8], error: int, sample: Sample) -> Coded:
    """The colour build's own stream (at ``error``) as :class:`Coded`: the encoder's
    seconds are the build's ``encode_seconds`` (wall; its CPU share is not known: nan)."""
    stream = colour.result.colors
    assert stream is not None
    quality = codec.checked(rgb, stream, error, sample)
    bits = 8 * len(stream) / max(len(rgb), 1)
    return Coded(stream, bits, quality, colour.timing("encode"), math.nan)


def warm_up(data: bytes, kind: str) -> None:
    """A small build of the scene without and with colours (the kernels compiled)."""
    for colors in (False, True):
        build_mesh(data, BuildOptions(depth=6, colors=colors), file_type=kind)


# --- the tables -------------------------------------------------------------------------


def _seconds(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f}"


def _bits(value: float) -> str:
    return f"{value:.2f}"


def _pct(share: float) -> str:
    return f"{100 * share:+.1f}%"


def print_build(rows: list[Depth]) -> None:
    print(
        f"  build  {'depth':>5} {'voxels':>11} | {'plain wall':>10} {'CPU':>7} {'vox':>6} "
        f"{'red':>5} | {'colour wall':>11} {'CPU':>7} {'vox+col':>7} {'sample':>6} "
        f"{'encode':>6} {'red':>5} {'write':>5} | {'+wall':>6} {'+CPU':>6}"
    )
    for r in rows:
        p, c = r.plain, r.colour
        print(
            f"         {r.depth:>5} {r.voxels:>11,} | {p.wall:>10.2f} {p.cpu:>7.2f} "
            f"{p.timing('voxelize'):>6.2f} {p.timing('reduce'):>5.2f} | {c.wall:>11.2f} "
            f"{c.cpu:>7.2f} {c.timing('voxelize'):>7.2f} {c.timing('sample'):>6.2f} "
            f"{c.timing('encode'):>6.2f} {c.timing('reduce'):>5.2f} {c.timing('write'):>5.2f} | "
            f"{_pct(r.overhead('wall')):>6} {_pct(r.overhead('cpu')):>6}"
        )


def print_bits(rows: list[Depth], errors: list[int]) -> None:
    head = "".join(f" | E={e:<3} bits  PSNR dB  enc wall  CPU" for e in errors)
    print(f"  bits   {'depth':>5} {'RGB8':>5} {'palette':>7}{head}")
    for r in rows:
        cells = "".join(
            f" | {r.coded[e].bits:>9.2f} {r.coded[e].psnr:>8.2f} {r.coded[e].wall:>9.2f} "
            f"{_seconds(r.coded[e].cpu):>4}"
            for e in errors
        )
        print(f"         {r.depth:>5} {24:>5.2f} {r.palette:>7.2f}{cells}")


def print_rays(rows: list[Depth]) -> None:
    print(
        f"  rays   {'depth':>5} {'rays':6} {'E':>3} {'count':>8} {'hit':>5} | Mrays/s: "
        f"{'plain':>6} {'colour':>6} {'slower':>7} | per CPU-s: {'plain':>6} {'colour':>6} "
        f"{'slower':>7}"
    )
    for r in rows:
        for x in r.rays:
            f, n = x.figures, x.count / 1e6
            print(
                f"         {r.depth:>5} {x.kind:6} {x.error:>3} {x.count:>8} {f.hit:>5.3f} | "
                f"{'':8} {n / f.plain:>6.2f} {n / f.color:>6.2f} {_pct(f.slower):>7} | "
                f"{'':10} {n / f.cpu_plain:>6.2f} {n / f.cpu_color:>6.2f} {_pct(f.cpu_slower):>7}"
            )


def print_scene(name: str, rows: list[Depth], args: argparse.Namespace) -> None:
    print(f"\n{name} (colour builds at E={args.build_error}; seconds)", flush=True)
    if not rows:
        print("  no depth measured")
        return
    print_build(rows)
    print_bits(rows, args.errors)
    print_rays(rows)
    sys.stdout.flush()


# --- the goals --------------------------------------------------------------------------


Point = tuple[str, int, float]
"""(scene, depth, figure)."""


def _verdict(points: list[Point], goal: float, show: Callable[[float], str]) -> str:
    """Whether every point meets ``goal`` (at most), and the worst."""
    if not points:
        return "not measured"
    misses = sum(p[2] > goal for p in points)
    worst = max(points, key=lambda p: p[2])
    state = "met" if not misses else f"MISSED at {misses} of {len(points)}"
    return f"{state} (worst {show(worst[2])}, {worst[0]} d{worst[1]})"


def _cell(value: float, goal: float, show: Callable[[float], str]) -> str:
    """A figure, marked ``!`` when it misses ``goal``."""
    return show(value) + ("!" if value > goal else " ")


def _slower(r: Depth, kind: str, error: int) -> float:
    found = [x.figures.cpu_slower for x in r.rays if x.kind == kind and x.error == error]
    return found[0] if found else math.nan


def summary_table(rows: list[tuple[str, Depth]], ray_errors: list[int]) -> None:
    """A row a scene and depth: what colours add to the build, bits at E=8, and how much
    slower the rays are (CPU time) at each ray ``E``; ``!``: the goal missed."""
    rays = "".join(f" {kind} E={e:<2}" for kind in ("camera", "random") for e in ray_errors)
    print(
        f"  {'scene':20} {'depth':>5} {'+build wall':>11} {'+build CPU':>11} {'E=8 bits':>9}{rays}"
    )
    for n, r in rows:
        bits = r.coded[GOAL_ERROR].bits if GOAL_ERROR in r.coded else math.nan
        goal_bits = GOAL_BITS if n in TEXTURED else math.inf
        cells = "".join(
            f" {_cell(_slower(r, kind, e), GOAL_RAYS, _pct):>{len(kind) + 5}}"
            for kind in ("camera", "random")
            for e in ray_errors
        )
        print(
            f"  {n:20} {r.depth:>5} {_cell(r.overhead('wall'), GOAL_BUILD, _pct):>11} "
            f"{_cell(r.overhead('cpu'), GOAL_BUILD, _pct):>11} "
            f"{_cell(bits, goal_bits, _bits):>9}{cells}"
        )


def print_summary(results: dict[str, list[Depth]], args: argparse.Namespace) -> None:
    print(
        f"\nSummary against the goals of issue 14 (colour builds at E={args.build_error}; "
        "rays: how much slower with colours, CPU time; !: the goal missed)"
    )
    rows = [(name, r) for name, scene in results.items() for r in scene]
    summary_table(rows, args.ray_errors)
    build = [
        f"{which} {_verdict([(n, r.depth, r.overhead(which)) for n, r in rows], GOAL_BUILD, _pct)}"
        for which in ("wall", "cpu")
    ]
    print(f"  colours add <= 50 % build time: {'; '.join(build)}")
    bits = [
        (n, r.depth, r.coded[GOAL_ERROR].bits)
        for n, r in rows
        if n in TEXTURED and GOAL_ERROR in r.coded
    ]
    print(f"  <= 2 bits/voxel at E=8 on the textured meshes: {_verdict(bits, GOAL_BITS, _bits)}")
    for kind in ("camera", "random"):
        verdicts = []
        for clock, slower in (("wall", "slower"), ("CPU", "cpu_slower")):
            points = [
                (f"{n} E={x.error}", r.depth, float(getattr(x.figures, slower)))
                for n, r in rows
                for x in r.rays
                if x.kind == kind
            ]
            verdicts.append(f"{clock} {_verdict(points, GOAL_RAYS, _pct)}")
        print(f"  <= 15 % slower {kind} rays: {'; '.join(verdicts)}")


# --- the run ----------------------------------------------------------------------------


def run_scene(name: str, deadline: float, args: argparse.Namespace) -> list[Depth]:
    """Every depth of one scene that fits before ``deadline`` (``time.perf_counter``)."""
    progress(f"{name}: making the scene")
    data, file_name = color_scenes.SCENES[name]()
    kind = file_name.rsplit(".", 1)[1]
    warm_up(data, kind)
    rows: list[Depth] = []
    for depth in args.depths:
        estimate = 4 * rows[-1].seconds if rows else 0.0
        if time.perf_counter() + estimate > deadline:
            print(f"{name} d{depth}: skipped (about {estimate:.0f} s: past the --budget)")
            continue
        progress(f"{name} d{depth}")
        rows.append(measure(data, kind, depth, args))
        progress(f"{name} d{depth}: {rows[-1].seconds:.0f} s")
    return rows


def header() -> None:
    from svdag_opencl.device import get_context

    device = get_context().description
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(
        f"CPU: {codec.cpu_name()}, {os.cpu_count()} cores; load average {load} (1, 5, 15 min); "
        f"OpenCL: {device['device']} ({device['platform']}); "
        f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
        flush=True,
    )


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--scenes", nargs="+", choices=list(color_scenes.SCENES), default=None)
    parser.add_argument("--depths", type=int, nargs="+", default=None)
    parser.add_argument(
        "--quick", action="store_true", help="a smoke run: depths 8 to 10, fewer rays"
    )
    parser.add_argument("--errors", type=int, nargs="+", default=[0, 4, 8])
    parser.add_argument("--build-error", type=int, default=0, help="E of the colour builds")
    parser.add_argument("--ray-errors", type=int, nargs="+", default=[0, 8])
    parser.add_argument("--size", type=int, default=None, help="camera image side (512)")
    parser.add_argument("--random", type=int, default=None, help="random rays (500000)")
    parser.add_argument("--repeat", type=int, default=3, help="turns of the rays")
    parser.add_argument(
        "--psnr-voxels", type=int, default=1_000_000, help="voxels the PSNR is taken on"
    )
    parser.add_argument("--budget", type=float, default=3600.0, help="seconds for the run")
    args = parser.parse_args(argv)
    args.scenes = args.scenes or list(color_scenes.SCENES)
    args.depths = args.depths or ([8, 9, 10] if args.quick else list(range(8, 14)))
    args.size = args.size or (128 if args.quick else 512)
    args.random = args.random or (50_000 if args.quick else 500_000)
    if min(args.depths) < 2 or min(args.errors + args.ray_errors + [args.build_error]) < 0:
        parser.error("depths are at least 2, errors at least 0")
    return args


def main(argv: list[str] | None = None) -> dict[str, list[Depth]]:
    args = parse(argv)
    header()
    start = time.perf_counter()
    results: dict[str, list[Depth]] = {}
    for i, name in enumerate(args.scenes):
        deadline = start + args.budget * (i + 1) / len(args.scenes)
        results[name] = run_scene(name, deadline, args)
        print_scene(name, results[name], args)
    print_summary(results, args)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"\n{time.perf_counter() - start:.0f} s in all; load average at the end {load}")
    return results


if __name__ == "__main__":
    main()
