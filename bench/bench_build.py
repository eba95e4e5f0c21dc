"""`make bench`: build times, peak memory and DAG sizes for the shared meshes.

Each build runs in its own process (`svdag build --stats`), so its peak RSS is its
own and the OpenCL set-up is outside `timings.total` as the stats define it. The
same run times trimesh's `mesh.voxelized(pitch)` at depth 9 for comparison.

    python bench/bench_build.py [--depths 9 10 11] [--meshes NAME ...] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from paths import MESHES

SVDAG = Path(sys.executable).parent / "svdag"

TRIMESH_SNIPPET = """
import resource, sys, time, trimesh
limit = int(sys.argv[3])
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
mesh = trimesh.load(sys.argv[1], force="mesh")
pitch = float(mesh.extents.max()) / 2 ** int(sys.argv[2])
t = time.perf_counter()
grid = mesh.voxelized(pitch)
elapsed = time.perf_counter() - t
print(elapsed, int(grid.filled_count), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def build(mesh: Path, depth: int, repeat: int) -> dict:
    """The fastest of ``repeat`` builds (by timings.total), each in a fresh process."""
    best: dict | None = None
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            out, stats = Path(tmp) / "out.svdag", Path(tmp) / "stats.json"
            subprocess.run(
                [SVDAG, "build", mesh, "-d", str(depth), "-o", out, "--stats", stats],
                check=True,
            )
            s = json.loads(stats.read_text())
            if best is None or s["timings"]["total"] < best["timings"]["total"]:
                best = s
    assert best is not None
    return best


TRIMESH_MEMORY = 8 << 30  # bytes of address space trimesh may take
TRIMESH_SECONDS = 300


def trimesh_voxelized(mesh: Path, depth: int) -> tuple[float, int, int] | str:
    """trimesh's time, voxel count and peak RSS; or why it did not finish."""
    try:
        run = subprocess.run(
            [sys.executable, "-c", TRIMESH_SNIPPET, mesh, str(depth), str(TRIMESH_MEMORY)],
            capture_output=True,
            text=True,
            timeout=TRIMESH_SECONDS,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"over {TRIMESH_SECONDS} s"
    if run.returncode != 0:
        return f"failed within {TRIMESH_MEMORY >> 30} GB ({run.stderr.strip().splitlines()[-1]})"
    seconds, voxels, rss = run.stdout.split()
    return float(seconds), int(voxels), int(rss)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[9, 10, 11])
    parser.add_argument("--meshes", nargs="+", default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-trimesh", action="store_true")
    args = parser.parse_args()
    names = args.meshes or sorted(p.name for p in MESHES.iterdir() if p.suffix != ".txt")

    head = (
        f"{'mesh':<22}{'depth':>5}{'load':>7}{'vox':>7}{'reduce':>7}{'write':>7}{'total':>7}"
        f"{'RSS MB':>8}{'voxels':>13}{'SVO nodes':>12}{'DAG nodes':>11}{'DAG MB':>8}{'ratio':>7}"
    )
    print(head)
    print("-" * len(head))
    for name in names:
        for depth in args.depths:
            s = build(MESHES / name, depth, args.repeat)
            t = s["timings"]
            print(
                f"{name:<22}{depth:>5}{t['load']:>7.3f}{t['voxelize']:>7.3f}{t['reduce']:>7.3f}"
                f"{t['write']:>7.3f}{t['total']:>7.3f}{s['peak_rss_bytes'] / 2**20:>8.0f}"
                f"{s['voxels']:>13,}{s['svo_nodes']:>12,}{s['dag_nodes']:>11,}"
                f"{s['dag_bytes'] / 2**20:>8.2f}{s['reduction']:>7.1f}",
                flush=True,
            )
    if not args.no_trimesh:
        print("\ntrimesh mesh.voxelized(pitch) at depth 9 (surface subdivision, not conservative):")
        for name in names:
            got = trimesh_voxelized(MESHES / name, 9)
            s = build(MESHES / name, 9, 1)
            ours = f"svdag {s['timings']['total']:6.3f} s {s['voxels']:>11,} voxels"
            if isinstance(got, str):
                print(f"{name:<22} trimesh {got}   {ours}", flush=True)
                continue
            seconds, voxels, rss = got
            print(
                f"{name:<22} trimesh {seconds:7.3f} s {voxels:>11,} voxels {rss / 2**20:6.0f} MB"
                f"   {ours}",
                flush=True,
            )
    print(f"\ndevice: {s['device']['device']} ({s['device']['platform']})")


if __name__ == "__main__":
    main()
