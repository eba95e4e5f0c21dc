"""Export time and size of the bunny per depth and format, beside OpenVDB's own conversion.

For each depth (default 10, 13 and 15) the bunny is built with the project's builder
(``build_mesh``, OpenCL on PoCL; kept in ``--cache``), loaded, and exported to each
format (``vdb``, ``hashdag``, ``binvox``; ``hashdag-colors`` needs colours, which this
mesh has not). Each export's wall time and file size are printed, then the file is
removed. Beside them: OpenVDB's mesh-to-level-set conversion of the same triangles
(``FloatGrid.createLevelSetFromPolygons``, half width 3, at the DAG's voxel size), run
in the Python that has OpenVDB's module.

Skipped, and said so: binvox above 1024^3 (refused by design); OpenVDB's level set
above ``--levelset-max-depth``.

Usage: ``.venv/bin/python bench/bench_export.py [--depths 10 13 15] [--cache DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from svdag import DAG
from svdag.export import EXPORTERS, find_openvdb_python
from svdag.export.binvox import MAX_RESOLUTION
from svdag_service.builder.pipeline import BuildOptions, build_mesh

from paths import MESHES

MESH = MESHES / "stanford_bunny.obj"
FORMATS = ("hashdag", "binvox", "vdb")

LEVELSET = r"""
import json, sys, time
import numpy as np
try:
    import pyopenvdb as vdb
except ImportError:
    import openvdb as vdb
points = np.load(sys.argv[1]).astype(np.float32)
faces = np.load(sys.argv[2]).astype(np.int32)
size, out = float(sys.argv[3]), sys.argv[4]
start = time.perf_counter()
grid = vdb.FloatGrid.createLevelSetFromPolygons(
    points, triangles=faces, transform=vdb.createLinearTransform(size), halfWidth=3.0)
built = time.perf_counter() - start
vdb.write(out, grids=[grid])
print(json.dumps({"build_s": built, "total_s": time.perf_counter() - start,
                  "active": grid.activeVoxelCount(), "leaves": grid.leafCount()}))
"""


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def load_dag(depth: int, cache: Path) -> tuple[DAG, float]:
    """The bunny's DAG at ``depth`` (built once into ``cache``) and its build time (s)."""
    path = cache / f"bunny-{depth}.svdag"
    seconds = float("nan")
    if not path.exists():
        start = time.perf_counter()
        data = build_mesh(MESH, BuildOptions(depth=depth)).data
        seconds = time.perf_counter() - start
        path.write_bytes(data)
    return DAG.load(path), seconds


def blocks_of(dag: DAG) -> int:
    """Non-empty 8^3 blocks of the grid (the octree's nodes of side 8)."""
    levels = dag.nodes.svo_level_nodes()
    return levels[-2] if len(levels) >= 2 else 1


def skip_reason(dag: DAG, fmt: str, args: argparse.Namespace) -> str | None:
    if fmt == "binvox" and dag.resolution > MAX_RESOLUTION:
        return f"refused: {dag.resolution}^3 is above binvox's {MAX_RESOLUTION}^3"
    return None


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the VDB helper), seconds."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run_export(dag: DAG, fmt: str, folder: Path) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds and bytes of one export."""
    out = folder / f"export.{fmt}"
    start, cpu = time.perf_counter(), cpu_seconds()
    EXPORTERS[fmt](dag, out)
    seconds, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    size = out.stat().st_size
    out.unlink()
    return seconds, cpu, size


def levelset(dag: DAG, folder: Path) -> dict[str, Any]:
    """OpenVDB's own conversion of the bunny at the DAG's voxel size."""
    python = find_openvdb_python()
    mesh = trimesh.load(MESH, force="mesh")
    np.save(folder / "points.npy", np.asarray(mesh.vertices))  # mesh units
    np.save(folder / "faces.npy", np.asarray(mesh.faces))
    out = folder / "levelset.vdb"
    done = subprocess.run(
        [python, "-c", LEVELSET, str(folder / "points.npy"), str(folder / "faces.npy"),
         repr(float(dag.grid.voxel_size)), str(out)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    result: dict[str, Any] = json.loads(done.stdout)
    result["bytes"] = out.stat().st_size
    out.unlink()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[10, 13, 15])
    parser.add_argument("--formats", nargs="+", default=list(FORMATS), choices=FORMATS)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "svdag-bench")
    parser.add_argument("--levelset-max-depth", type=int, default=10)
    args = parser.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores, load average {load:.1f}")
    print(f"mesh: {MESH.name}; wall and CPU seconds (with the VDB helper's) of one export")
    print(f"{'depth':>5} {'format':<10} {'wall s':>9} {'cpu s':>9} {'bytes':>14}  notes")
    with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
        folder = Path(tmp)
        for depth in args.depths:
            dag, built = load_dag(depth, args.cache)
            note = f"DAG {dag.nbytes:,} B, {dag.voxels:,} voxels, {blocks_of(dag):,} 8^3 blocks"
            if built == built:
                note += f", built in {built:.1f} s"
            print(f"{depth:>5} {'(svdag)':<10} {'':>9} {'':>9} {dag.nbytes:>14,}  {note}")
            for fmt in args.formats:
                reason = skip_reason(dag, fmt, args)
                if reason is not None:
                    print(f"{depth:>5} {fmt:<10} {'-':>9} {'-':>9} {'-':>14}  {reason}")
                    continue
                seconds, cpu, size = run_export(dag, fmt, folder)
                print(f"{depth:>5} {fmt:<10} {seconds:>9.2f} {cpu:>9.2f} {size:>14,}", flush=True)
            if depth <= args.levelset_max_depth:
                wall, cpu = time.perf_counter(), cpu_seconds()
                ls = levelset(dag, folder)
                wall, cpu = time.perf_counter() - wall, cpu_seconds() - cpu
                print(
                    f"{depth:>5} {'levelset':<10} {wall:>9.2f} {cpu:>9.2f} {ls['bytes']:>14,}  "
                    f"OpenVDB createLevelSetFromPolygons: {ls['build_s']:.2f} s to build, "
                    f"{ls['active']:,} active voxels, {ls['leaves']:,} leaves",
                    flush=True,
                )
            else:
                print(f"{depth:>5} {'levelset':<10} {'-':>9} {'-':>9} {'-':>14}  skipped (> depth "
                      f"{args.levelset_max_depth})")  # fmt: skip
            del dag
    sys.stdout.flush()


if __name__ == "__main__":
    main()
