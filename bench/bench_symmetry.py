"""SSVDAG against the plain DAG: bytes, stored nodes and build time, per mesh and depth.

Each mesh is built with the real builder (``build_mesh``, the plain ``.svdag`` v1 file),
read back, reduced under the 8 mirrors and written as an SSVDAG file
(``builder.ssvdag_encode.symmetric_file``, the builder's hook), and the SSVDAG file is
read back (``svdag.ssvdag.decode_ssvdag``), which must give the plain DAG array for array.

Columns: *plain B* the v1 payload (``svdag_bytes``); *ssvdag B* the SSVDAG payload
(``dag_bytes``); *ratio* their quotient (``symmetry_ratio``; goal at depth 15 and above:
<= 0.55); *nodes* stored nodes, plain and mirror-minimal; *est* the estimate of a plain DAG
with the same 16/32-bit pointers (``symmetry.plain_sizes``) over the v1 payload, i.e. what
pointer compaction alone would give; *build s* the plain build's wall time; *sym s* the
reduction and the SSVDAG file; *over* ``sym s / build s`` (goal <= 0.30); *cpu over* the same
for CPU seconds (process time: less sensitive to a loaded machine); *read s* the reader.
Timings are the best of ``--repeat`` runs (1 by default).

    python bench/bench_symmetry.py [--max-depth 15] [--min-depth 10] [--meshes NAME ...]
        [--json OUT] [--plain-only] [--repeat N]

``--plain-only`` builds the plain DAGs and stops (for a peak-memory baseline with
``/usr/bin/time -v``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag.nodes import DagNodes
from svdag.ssvdag import decode_ssvdag
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.ssvdag_encode import symmetric_file
from svdag_service.builder.symmetry import plain_sizes

from paths import MESHES

DEFAULT_MESHES = ["stanford_bunny.obj", "sponza_decimated.obj", "fandisk.obj", "teapot.obj"]


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def same_dag(a: DagNodes, b: DagNodes) -> bool:
    """Whether two DAGs are equal array for array."""
    levels = zip(a.interior, b.interior, strict=True)
    return np.array_equal(a.leaves, b.leaves) and all(
        np.array_equal(x.masks, y.masks) and np.array_equal(x.children, y.children)
        for x, y in levels
    )


def clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _timed(run: Any, repeat: int) -> tuple[Any, float, float]:
    """``run()``'s result and its smallest wall and CPU seconds over ``repeat`` runs."""
    best_wall = best_cpu = float("inf")
    result = None
    for _ in range(repeat):
        wall0, cpu0 = clock()
        result = run()
        wall1, cpu1 = clock()
        best_wall, best_cpu = min(best_wall, wall1 - wall0), min(best_cpu, cpu1 - cpu0)
    return result, best_wall, best_cpu


def measure(mesh: Path, depth: int, repeat: int = 1) -> dict[str, Any]:
    """One mesh at one depth: bytes, counts, timings (seconds, the best of ``repeat``)."""
    built, build_s, build_cpu_s = _timed(
        lambda: build_mesh(mesh, BuildOptions(depth=depth)), repeat
    )
    plain_file = svdag_format.decode(built.data)
    plain = svdag_format.to_nodes(plain_file)
    header = plain_file.header
    extra = {"builder": header["builder"], "stats": header["stats"]}
    grid = Grid.from_header(header)
    (stats, data), sym_s, sym_cpu_s = _timed(lambda: symmetric_file(plain, grid, extra), repeat)
    wall3, _ = clock()
    same = same_dag(decode_ssvdag(data), plain)
    wall4, _ = clock()
    return {
        "mesh": mesh.name,
        "depth": depth,
        "svdag_bytes": stats["svdag_bytes"],
        "ssvdag_bytes": stats["dag_bytes"],
        "symmetry_ratio": stats["symmetry_ratio"],
        "plain_compact_estimate": plain_sizes(plain).compact_bytes,
        "plain_nodes": stats["svdag_nodes"],
        "ssvdag_nodes": stats["dag_nodes"],
        "plain_level_nodes": [lv["svdag_nodes"] for lv in stats["levels"]],
        "ssvdag_level_nodes": [lv["dag_nodes"] for lv in stats["levels"]],
        "file_bytes": len(data),
        "build_s": build_s,
        "build_cpu_s": build_cpu_s,
        "plain_write_s": built.stats["timings"]["write"],
        "sym_s": sym_s,
        "sym_cpu_s": sym_cpu_s,
        "read_s": wall4 - wall3,
        "same": same,
    }


HEADER = (
    f"{'mesh':<21}{'D':>3}{'plain B':>13}{'ssvdag B':>12}{'ratio':>7}{'est':>7}"
    f"{'plain nodes':>13}{'mirror':>11}{'build s':>9}{'sym s':>8}{'over':>6}{'cpu over':>9}"
    f"{'read s':>8}  same"
)


def row(r: dict[str, Any]) -> str:
    return (
        f"{r['mesh']:<21}{r['depth']:>3}{r['svdag_bytes']:>13}{r['ssvdag_bytes']:>12}"
        f"{r['symmetry_ratio']:>7.3f}{r['plain_compact_estimate'] / r['svdag_bytes']:>7.3f}"
        f"{r['plain_nodes']:>13}{r['ssvdag_nodes']:>11}{r['build_s']:>9.1f}{r['sym_s']:>8.1f}"
        f"{r['sym_s'] / r['build_s']:>6.2f}{r['sym_cpu_s'] / r['build_cpu_s']:>9.2f}"
        f"{r['read_s']:>8.1f}  {r['same']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--min-depth", type=int, default=10)
    parser.add_argument("--max-depth", type=int, default=15)
    parser.add_argument("--meshes", nargs="+", default=DEFAULT_MESHES)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    parser.add_argument("--plain-only", action="store_true", help="build the plain DAGs only")
    parser.add_argument("--repeat", type=int, default=1, help="timings: the best of N runs")
    args = parser.parse_args()
    print(f"CPU: {cpu_name()}")
    if args.plain_only:
        for name in args.meshes:
            for depth in range(args.min_depth, args.max_depth + 1):
                build_mesh(MESHES / name, BuildOptions(depth=depth))
        return
    build_mesh(MESHES / args.meshes[0], BuildOptions(depth=8))  # warm-up: kernels, imports
    print(HEADER)
    rows = []
    for name in args.meshes:
        for depth in range(args.min_depth, args.max_depth + 1):
            rows.append(measure(MESHES / name, depth, args.repeat))
            print(row(rows[-1]), flush=True)
            if args.json is not None:
                args.json.write_text(json.dumps(rows, indent=1))
    if not all(r["same"] for r in rows):
        raise SystemExit("an SSVDAG file does not read back as its plain DAG")


if __name__ == "__main__":
    main()
