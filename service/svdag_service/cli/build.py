"""``svdag build`` and ``svdag reduce``: make ``.svdag`` files on this machine."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from svdag_opencl.device import configure

from svdag import format as svdag_format
from svdag.exceptions import FormatError
from svdag_service.builder.mesh import MeshError
from svdag_service.builder.pipeline import (
    DEFAULT_DEPTH,
    ENCODINGS,
    MIN_DEPTH,
    BuildOptions,
    Progress,
    build_mesh,
    dag_counts,
    peak_rss_bytes,
    reencode,
)
from svdag_service.fileio import write_atomic
from svdag_service.settings import Settings


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``build`` and ``reduce`` to the ``svdag`` command's subparsers."""
    build = sub.add_parser(
        "build",
        help="voxelize a mesh and write its minimal sparse voxel DAG",
        description="Voxelize a triangle mesh (OBJ, PLY, STL, OFF, GLB, glTF) conservatively "
        "on OpenCL and write its minimal sparse voxel DAG as a .svdag file. MESH may also be "
        "a voxel grid (.binvox, .vdb, or a .zip of an ooc_svo_builder octree): its set "
        "voxels are reduced as they are, at the grid's own depth and placement.",
    )
    build.add_argument("mesh", type=Path, metavar="MESH")
    build.add_argument(
        "-d",
        "--depth",
        type=int,
        default=None,
        help=f"grid of 2^DEPTH voxels a side (default {DEFAULT_DEPTH}, at least {MIN_DEPTH}; "
        "a voxel grid: its own, and a DEPTH given must hold it)",
    )
    build.add_argument(
        "-o", "--output", type=Path, metavar="OUT.svdag", help="default: MESH's name + .svdag"
    )
    build.add_argument("--stats", type=Path, metavar="STATS.json", help="write statistics here")
    build.add_argument(
        "--bounds",
        type=float,
        nargs=4,
        metavar=("X", "Y", "Z", "SIDE"),
        help="grid cube: minimum corner and side in mesh units (default: around the mesh)",
    )
    build.add_argument(
        "--brick-depth",
        type=int,
        default=None,
        help="voxelize in bricks of 2^N voxels a side (default 10 up to depth 12, then 11); "
        "the output does not depend on it",
    )
    build.add_argument(
        "--colors",
        action="store_true",
        help="also keep every voxel's colour (textures, vertex and material colours) in a "
        "version 2 file; MESH may then be a .zip of an OBJ with its MTL and images",
    )
    build.add_argument(
        "--color-error",
        type=int,
        default=0,
        metavar="E",
        help="with --colors, the most any channel of a stored colour may differ from the "
        "sampled one (0..255, default 0: lossless)",
    )
    build.add_argument(
        "--encoding",
        choices=ENCODINGS,
        default=ENCODINGS[0],
        help="svdag: the plain DAG (default); ssvdag: the DAG minimal under the 8 mirrors "
        "of the cube, about half the bytes (docs/format.md, 'The ssvdag encoding')",
    )
    build.set_defaults(func=run_build)

    reduce = sub.add_parser(
        "reduce",
        help="reduce an ooc_svo_builder octree to its minimal DAG",
        description="Read a sparse voxel octree written by ooc_svo_builder (MODEL.octree and "
        "MODEL.octreenodes beside it) and write its minimal DAG as a .svdag file.",
    )
    reduce.add_argument("octree", type=Path, metavar="MODEL.octree")
    reduce.add_argument("-o", "--output", type=Path, metavar="OUT.svdag")
    reduce.add_argument("--stats", type=Path, metavar="STATS.json")
    reduce.set_defaults(func=run_reduce)


def fail(message: str) -> int:
    """Print one line on stderr and return exit status 2."""
    print(f"svdag: {message}", file=sys.stderr)
    return 2


def _progress_bar() -> tuple[Progress | None, Any]:
    if not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(
        total=100,
        unit="%",
        file=sys.stderr,
        bar_format="{desc:>9} {bar} {percentage:3.0f}% {elapsed}<{remaining}",
    )

    def update(stage: str, fraction: float) -> None:
        bar.set_description_str(stage)
        bar.n = round(100 * fraction, 1)
        bar.refresh()

    return update, bar


def _check_output(path: Path) -> str | None:
    parent = path.resolve().parent
    if not parent.is_dir():
        return f"output directory {str(parent)!r} does not exist"
    if not os.access(parent, os.W_OK):
        return f"cannot write to {str(parent)!r}"
    return None


def _check_outputs(*paths: Path | None) -> str | None:
    """Why one of the output files (``None``: not asked for) cannot be written, if any."""
    for path in paths:
        if path is not None and (problem := _check_output(path)):
            return problem
    return None


def _write(path: Path, data: bytes) -> None:
    """Write an output file atomically (through a symbolic link to its target)."""
    write_atomic(path.resolve(), data)


def _finish(output: Path, stats_path: Path | None, stats: dict[str, Any]) -> int:
    """Write the statistics (if asked for), print the summary; exit status 0."""
    if stats_path is not None:
        _write(stats_path, (json.dumps(stats, indent=2) + "\n").encode())
    _summary(output, stats)
    return 0


def _grid_kind(path: Path) -> str | None:
    """The voxel grid type of the file at ``path`` (by its name, a zip by its entries), or
    None for a mesh."""
    from svdag_service.builder.grid_inputs import GRID_TYPES, zip_holds_octree

    suffix = path.suffix.lower().lstrip(".")
    if suffix == "zip":
        return "octree" if zip_holds_octree(path) else None
    return suffix if suffix in GRID_TYPES else None


def run_build(args: argparse.Namespace) -> int:
    """``svdag build``: voxelize and reduce a mesh file (or reduce a voxel grid); exit
    status 0, or 2 (bad input)."""
    mesh: Path = args.mesh
    output: Path = args.output or Path(mesh.stem + ".svdag")
    try:
        kind = _grid_kind(mesh)
    except MeshError as exc:
        return fail(f"{mesh}: {exc}")
    if kind is not None:
        return _run_grid_build(args, kind, output)
    configure(Settings().opencl_platform)
    options = BuildOptions(
        depth=DEFAULT_DEPTH if args.depth is None else args.depth,
        bounds=tuple(args.bounds) if args.bounds else None,
        brick_depth=args.brick_depth,
        colors=args.colors,
        color_error=args.color_error,
        encoding=args.encoding,
    )
    try:
        options.validate()
    except ValueError as exc:
        return fail(str(exc))
    if problem := _check_outputs(output, args.stats):
        return fail(problem)
    progress, bar = _progress_bar()
    try:
        result = build_mesh(mesh, options, progress=progress, allow_external=True)
    except (MeshError, OverflowError) as exc:  # (OverflowError: beyond the encoding)
        return fail(f"{mesh}: {exc}")
    except MemoryError:
        return fail(f"out of memory building {mesh} at depth {options.depth}")
    finally:
        if bar is not None:
            bar.close()
    for warning in result.stats.get("warnings", []):
        print(f"svdag: warning: {mesh}: {warning}", file=sys.stderr)
    t0 = time.perf_counter()
    _write(output, result.data)
    stats = result.stats
    elapsed = time.perf_counter() - t0
    stats["timings"]["write"] += elapsed
    stats["timings"]["total"] += elapsed
    return _finish(output, args.stats, stats)


def _run_grid_build(args: argparse.Namespace, kind: str, output: Path) -> int:
    """``svdag build GRID``: the minimal DAG of a voxel grid file."""
    from svdag_service.builder.grid_inputs import build_grid

    if args.bounds or args.colors or args.color_error:
        return fail(f"{args.mesh}: a {kind} voxel grid is built without --bounds or --colors")
    if problem := _check_outputs(output, args.stats):
        return fail(problem)
    try:
        result = build_grid(args.mesh, kind, args.depth)
    except MeshError as exc:
        return fail(f"{args.mesh}: {exc}")
    except OSError as exc:
        return fail(f"cannot read {str(args.mesh)!r}: {exc.strerror or exc}")
    if args.encoding != ENCODINGS[0]:
        try:
            result = reencode(result, args.encoding)
        except OverflowError as exc:  # beyond the encoding's addresses
            return fail(f"{args.mesh}: {exc}")
    _write(output, result.data)
    return _finish(output, args.stats, result.stats)


def run_reduce(args: argparse.Namespace) -> int:
    """``svdag reduce``: the minimal DAG of an ooc_svo_builder octree; exit status 0 or 2."""
    from svdag_service.builder.octree import read_octree
    from svdag_service.builder.reduce import dag_from_voxels

    source: Path = args.octree
    output: Path = args.output or Path(source.stem + ".svdag")
    if problem := _check_outputs(output, args.stats):
        return fail(problem)
    start = time.perf_counter()
    try:
        header, voxels = read_octree(source)
    except FormatError as exc:
        return fail(str(exc))
    loaded = time.perf_counter()
    dag = dag_from_voxels(voxels, header.depth)
    reduced = time.perf_counter()
    counts, data = _encode_octree_dag(dag, len(voxels))
    _write(output, data)
    done = time.perf_counter()
    stats = dict(counts)
    stats["timings"] = {
        "load": loaded - start,
        "reduce": reduced - loaded,
        "write": done - reduced,
        "total": done - start,
    }
    stats["peak_rss_bytes"] = peak_rss_bytes()
    return _finish(output, args.stats, stats)


def _encode_octree_dag(dag: svdag_format.DagNodes, voxels: int) -> tuple[dict[str, Any], bytes]:
    """The counts and the ``.svdag`` file of an octree's DAG: a grid of unit voxels at 0."""
    grid = {"origin": [0.0, 0.0, 0.0], "voxel_size": 1.0}
    counts = dag_counts(dag, voxels=voxels, triangles=None, grid=grid)
    data = svdag_format.encode(
        dag,
        voxels=voxels,
        origin=(0.0, 0.0, 0.0),
        voxel_size=1.0,
        extra={"stats": counts},
    )
    return counts, data


def _summary(output: Path, stats: dict[str, Any]) -> None:
    if not sys.stderr.isatty():
        return
    print(
        f"{output}: {stats['resolution']}^3, {stats['voxels']:,} voxels, "
        f"{stats['dag_nodes']:,} DAG nodes ({stats['dag_bytes']:,} bytes, "
        f"{stats['reduction']:.1f}x fewer nodes than the SVO), "
        f"{stats['timings']['total']:.2f} s",
        file=sys.stderr,
    )
