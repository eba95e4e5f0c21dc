"""Node counts and estimated bytes of the minimal DAG under mirror symmetry vs the plain DAG.

Each mesh is built with the real builder (``build_mesh``), read back (``decode`` and
``to_nodes``), reduced under the 8 mirrors (``builder.symmetry.reduce_symmetric``) and
expanded again, which must give the plain DAG array for array. Sizes (see
``symmetry.SizeEstimate``): *v1* is the ``.svdag`` v1 payload of the plain DAG; *wide* the
symmetric DAG with 32-bit words (29-bit index + 3 mirror bits); *compact* 16-bit node
headers and 16/32-bit pointers by reference-count rank, for both DAGs.

    python bench/bench_symmetry_counts.py [--depths 9 10 12] [--meshes NAME ...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from svdag import format as svdag_format
from svdag.symmetric import to_plain
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.symmetry import plain_sizes, reduce_symmetric, symmetric_sizes

from paths import MESHES

DEFAULT_MESHES = ["stanford_bunny.obj", "sponza_decimated.obj", "fandisk.obj", "teapot.obj"]


def same_dag(a: svdag_format.DagNodes, b: svdag_format.DagNodes) -> bool:
    """Whether two DAGs are equal array for array."""
    levels = zip(a.interior, b.interior, strict=True)
    return np.array_equal(a.leaves, b.leaves) and all(
        np.array_equal(x.masks, y.masks) and np.array_equal(x.children, y.children)
        for x, y in levels
    )


def measure(mesh: Path, depth: int) -> dict[str, Any]:
    """One mesh at one depth: counts, sizes and timings (seconds)."""
    data = build_mesh(mesh, BuildOptions(depth=depth)).data
    plain = svdag_format.to_nodes(svdag_format.decode(data))
    start = time.perf_counter()
    sym = reduce_symmetric(plain)
    reduced = time.perf_counter()
    expanded_ok = same_dag(to_plain(sym), plain)
    expanded = time.perf_counter()
    p, s = plain_sizes(plain), symmetric_sizes(sym)
    return {
        "mesh": mesh.name,
        "depth": depth,
        "plain_nodes": p.nodes,
        "sym_nodes": s.nodes,
        "node_ratio": s.total_nodes / p.total_nodes,
        "leaf_ratio": s.nodes[-1] / p.nodes[-1],
        "v1_bytes": p.wide_bytes,
        "plain_compact_bytes": p.compact_bytes,
        "sym_wide_bytes": s.wide_bytes,
        "sym_compact_bytes": s.compact_bytes,
        "wide_vs_v1": s.wide_bytes / p.wide_bytes,
        "compact_vs_v1": s.compact_bytes / p.wide_bytes,
        "compact_vs_plain_compact": s.compact_bytes / p.compact_bytes,
        "reduce_s": reduced - start,
        "expand_s": expanded - reduced,
        "expansion_equal": expanded_ok,
    }


HEADER = (
    f"{'mesh':<22}{'D':>3}{'plain nodes':>13}{'sym nodes':>11}{'nodes':>7}{'leaves':>8}"
    f"{'v1 B':>12}{'sym wide':>10}{'sym cmp':>9}{'cmp/cmp':>9}{'reduce s':>10}  same"
)


def row(r: dict[str, Any]) -> str:
    return (
        f"{r['mesh']:<22}{r['depth']:>3}{sum(r['plain_nodes']):>13}{sum(r['sym_nodes']):>11}"
        f"{r['node_ratio']:>7.3f}{r['leaf_ratio']:>8.3f}{r['v1_bytes']:>12}"
        f"{r['wide_vs_v1']:>10.3f}{r['compact_vs_v1']:>9.3f}{r['compact_vs_plain_compact']:>9.3f}"
        f"{r['reduce_s']:>10.2f}  {r['expansion_equal']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[9, 10, 12])
    parser.add_argument("--meshes", nargs="+", default=DEFAULT_MESHES)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    print("ratios: sym/plain nodes, leaves; sym wide and compact bytes / v1; compact/compact")
    print(HEADER)
    rows = []
    for name in args.meshes:
        for depth in args.depths:
            rows.append(measure(MESHES / name, depth))
            print(row(rows[-1]), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    if not all(r["expansion_equal"] for r in rows):
        raise SystemExit("an expansion differs from its plain DAG")


if __name__ == "__main__":
    main()
