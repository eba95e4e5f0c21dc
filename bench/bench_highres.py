"""`make bench-highres`: build sweeps over depth, the seed's Figure 1.

For each mesh and depth (default 8..17) one `svdag build --stats` in its own
process; prints a row per build, writes ``docs/highres.csv`` and plots memory
against resolution (SVO and DAG bytes, log scale, one line per mesh) to
``docs/highres.png``. A mesh's sweep stops at the first build over ``--timeout``.

    python bench/bench_highres.py [--min-depth 8] [--max-depth 17] [--meshes NAME ...]
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from paths import MESHES, ROOT

DOCS = ROOT / "docs"
SVDAG = Path(sys.executable).parent / "svdag"

COLUMNS = [
    "mesh", "depth", "resolution", "load_s", "voxelize_s", "reduce_s", "write_s", "total_s",
    "peak_rss_mb", "voxels", "svo_nodes", "dag_nodes", "svo_bytes", "dag_bytes", "reduction",
    "bits_per_voxel",
]  # fmt: skip


def build(mesh: Path, depth: int, timeout: float) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        out, stats = Path(tmp) / "out.svdag", Path(tmp) / "stats.json"
        try:
            subprocess.run(
                [SVDAG, "build", mesh, "-d", str(depth), "-o", out, "--stats", stats],
                check=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired:
            return None
        s: dict = json.loads(stats.read_text())
    t = s["timings"]
    return {
        "mesh": mesh.stem,
        "depth": depth,
        "resolution": s["resolution"],
        "load_s": round(t["load"], 3),
        "voxelize_s": round(t["voxelize"], 3),
        "reduce_s": round(t["reduce"], 3),
        "write_s": round(t["write"], 3),
        "total_s": round(t["total"], 3),
        "peak_rss_mb": round(s["peak_rss_bytes"] / 2**20, 1),
        "voxels": s["voxels"],
        "svo_nodes": s["svo_nodes"],
        "dag_nodes": s["dag_nodes"],
        "svo_bytes": s["svo_bytes"],
        "dag_bytes": s["dag_bytes"],
        "reduction": round(s["reduction"], 2),
        "bits_per_voxel": round(s["bits_per_voxel"], 3),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    meshes = sorted({r["mesh"] for r in rows})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, mesh in enumerate(meshes):
        mine = sorted((r for r in rows if r["mesh"] == mesh), key=lambda r: r["depth"])
        res = [r["resolution"] for r in mine]
        colour = colours[i % len(colours)]
        ax.plot(res, [r["svo_bytes"] for r in mine], "--", color=colour, label=f"{mesh} SVO")
        ax.plot(res, [r["dag_bytes"] for r in mine], "-o", color=colour, ms=3, label=f"{mesh} DAG")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("resolution (voxels a side)")
    ax.set_ylabel("memory (bytes)")
    ax.set_title("Sparse voxel octree vs minimal DAG, 4x4x4 leaves")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--min-depth", type=int, default=8)
    parser.add_argument("--max-depth", type=int, default=17)
    parser.add_argument("--meshes", nargs="+", default=None)
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds per build")
    parser.add_argument("--out", type=Path, default=DOCS / "highres.csv")
    args = parser.parse_args()
    names = args.meshes or sorted(p.name for p in MESHES.iterdir() if p.suffix != ".txt")
    rows: list[dict] = []
    print(" ".join(f"{c:>12}" for c in COLUMNS), flush=True)
    for name in names:
        for depth in range(args.min_depth, args.max_depth + 1):
            row = build(MESHES / name, depth, args.timeout)
            if row is None:
                print(f"{name} depth {depth}: over {args.timeout:.0f} s, sweep stopped", flush=True)
                break
            rows.append(row)
            print(" ".join(f"{row[c]!s:>12}" for c in COLUMNS), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
