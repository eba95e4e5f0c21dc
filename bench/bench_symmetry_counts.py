"""Node counts and estimated bytes of the minimal DAG under mirror symmetry vs the plain DAG.

Each mesh is built with the real builder (``build_mesh``), read back (``decode`` and
``to_nodes``), reduced under the 8 mirrors (``builder.symmetry.reduce_symmetric``) and
expanded again, which must give the plain DAG array for array. Sizes (see
``symmetry.SizeEstimate``): *v1* is the ``.svdag`` v1 payload of the plain DAG; *wide* the
symmetric DAG with 32-bit words (29-bit index + 3 mirror bits); *compact* 16-bit node
headers and 16/32-bit pointers by reference-count rank, for both DAGs.

    python bench/bench_symmetry_counts.py [--depths 9 10 12] [--meshes NAME ...] [--json OUT]
        [--permutations]

``--permutations`` is a counting experiment instead: the stored node counts of the minimal
DAG under the 8 mirrors and under all 48 transforms of the cube (axis permutations times
mirrors), found by hashing every node's content under each transform (64-bit hashes: a
collision would merge two nodes; the mirror counts are checked against the exact
reduction), and estimated bytes with 16/32-bit pointers whose transform takes 3 bits
(mirrors: 13-bit short numbers) or 6 bits (48 transforms: 10-bit short numbers).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag.nodes import DagNodes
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


# ------------------------------------------------------------------ 48 transforms (counting)

_MIX = np.uint64(0x9E3779B97F4A7C15)


def cube_transforms(size: int) -> list[NDArray[np.int64]]:
    """The 48 transforms of a ``size^3`` cube as index maps over ``x + size y + size^2 z``:
    ``out[T][i]`` is where cell ``i`` goes. Permutation ``p`` then mirror ``m``; the
    first 8 (``p`` the identity) are the mirrors ``m = 0..7``."""
    cells = np.arange(size**3)
    coords = np.stack([cells % size, (cells // size) % size, cells // size**2], axis=1)
    maps = []
    for perm in itertools.permutations(range(3)):
        for m in range(8):
            v = coords[:, perm]
            v = np.where([(m >> a) & 1 for a in range(3)], size - 1 - v, v)
            maps.append(v[:, 0] + size * v[:, 1] + size * size * v[:, 2])
    return maps


def _mix(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(31))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(29))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(32))


def leaf_hashes(leaves: NDArray[np.uint64], maps: list[NDArray[np.int64]]) -> NDArray[np.uint64]:
    """(n, T) hashes of each leaf transformed by each transform (byte lookup tables)."""
    out = np.zeros((leaves.shape[0], len(maps)), dtype=np.uint64)
    as_bytes = leaves.astype("<u8").view(np.uint8).reshape(-1, 8)
    values = np.arange(256)
    for t, where in enumerate(maps):
        moved = np.zeros(leaves.shape[0], dtype=np.uint64)
        for j in range(8):
            table = np.zeros(256, dtype=np.uint64)
            for bit in range(8):
                on = ((values >> bit) & 1).astype(np.uint64)
                table |= on << np.uint64(where[8 * j + bit])
            moved |= table[as_bytes[:, j]]
        out[:, t] = _mix(moved)
    return out


def interior_hashes(
    masks: NDArray[np.uint8],
    children: NDArray[np.uint32],
    below: NDArray[np.uint64],
    maps: list[NDArray[np.int64]],
) -> NDArray[np.uint64]:
    """(n, T) hashes of interior nodes transformed by each transform: a sum over the
    children of a mix of (where the child goes, the child's hash under that transform)."""
    present = ((masks[:, None] >> np.arange(8, dtype=np.uint8)) & 1).astype(bool)
    owner, octant = np.nonzero(present)
    out = np.zeros((masks.shape[0], len(maps)), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for t, where in enumerate(maps):
            term = _mix(below[children, t] * _MIX + (1 + where[octant]).astype(np.uint64))
            np.add.at(out[:, t], owner, term)
            out[:, t] = _mix(out[:, t])
    return out


def _classes(h: NDArray[np.uint64], transforms: int) -> NDArray[np.int64]:
    """Each node's class: the smallest of its hashes over the first ``transforms``."""
    _, cls = np.unique(h[:, :transforms].min(axis=1), return_inverse=True)
    return cls.reshape(-1)


def _estimate(dag: DagNodes, cls: list[NDArray[np.int64]], index_bits: int) -> int:
    """Bytes with 16-bit node headers, 16-bit pointers to the ``2^index_bits`` most
    referenced stored nodes of a level, 32-bit ones to the others, 64-bit leaves."""
    total = 8 * (int(cls[-1].max()) + 1 if cls[-1].size else 0)
    for lvl, mine, below in zip(dag.interior, cls[:-1], cls[1:], strict=True):
        _, reps = np.unique(mine, return_index=True)  # one plain node per stored node
        is_rep = np.zeros(lvl.nodes, dtype=bool)
        is_rep[reps] = True
        kids = lvl.children[np.repeat(is_rep, np.diff(lvl.first_child()))]
        refs = np.sort(np.bincount(below[kids]))[::-1]
        total += 2 * reps.shape[0] + 2 * kids.shape[0] + 2 * int(refs[1 << index_bits :].sum())
    return total


def transform_counts(mesh: Path, depth: int) -> dict[str, Any]:
    """Stored nodes under 8 mirrors and under 48 transforms (hash classes), and bytes."""
    data = build_mesh(mesh, BuildOptions(depth=depth)).data
    plain = svdag_format.to_nodes(svdag_format.decode(data))
    maps_leaf, maps_node = cube_transforms(4), cube_transforms(2)
    h = leaf_hashes(plain.leaves, maps_leaf)
    hashes = [h]
    for lvl in reversed(plain.interior):
        h = interior_hashes(lvl.masks, lvl.children, h, maps_node)
        hashes.insert(0, h)
    mirror = [_classes(x, 8) for x in hashes]
    cube = [_classes(x, 48) for x in hashes]
    exact = reduce_symmetric(plain).level_nodes()
    mirror_nodes = [int(c.max()) + 1 if c.size else 0 for c in mirror]
    return {
        "mesh": mesh.name,
        "depth": depth,
        "plain_nodes": sum(plain.level_nodes()),
        "mirror_nodes": sum(mirror_nodes),
        "mirror_exact": sum(exact),
        "mirror_checked": mirror_nodes == exact,
        "cube_nodes": sum(int(c.max()) + 1 if c.size else 0 for c in cube),
        "v1_bytes": 4 * sum(plain.level_words()),
        "mirror_bytes": _estimate(plain, mirror, 13),
        "cube_bytes": _estimate(plain, cube, 10),
    }


def transform_row(r: dict[str, Any]) -> str:
    return (
        f"{r['mesh']:<22}{r['depth']:>3}{r['plain_nodes']:>12}{r['mirror_nodes']:>11}"
        f"{r['cube_nodes']:>11}{r['cube_nodes'] / r['mirror_nodes']:>8.3f}"
        f"{r['mirror_bytes'] / r['v1_bytes']:>9.3f}{r['cube_bytes'] / r['v1_bytes']:>9.3f}"
        f"  {r['mirror_checked']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[9, 10, 12])
    parser.add_argument("--meshes", nargs="+", default=DEFAULT_MESHES)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    parser.add_argument("--permutations", action="store_true", help="48 transforms, counted")
    args = parser.parse_args()
    if args.permutations:
        print(
            f"{'mesh':<22}{'D':>3}{'plain':>12}{'mirrors':>11}{'48 trans':>11}{'48/8':>8}"
            f"{'8 B/v1':>9}{'48 B/v1':>9}  counts checked"
        )
        for name in args.meshes:
            for depth in args.depths:
                print(transform_row(transform_counts(MESHES / name, depth)), flush=True)
        return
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
