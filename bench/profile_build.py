"""`make profile-build`: where one build's time goes, phase by phase and thread by thread.

One ``build_mesh`` of a shared mesh at a depth, with the builder's steps timed from the
outside (its functions wrapped here; the builder itself is unchanged) and counted:

- voxelize thread: per brick the host set-up (binning kept apart), the voxelize kernel
  (``_fill``, waiting for it included), the leaf collection; bricks, leaves and the bytes
  the leaves bring back to the host (a 4-byte code and an 8-byte mask each);
- reduce thread: the leaf-level inserts, the interior levels' host work (parent codes
  and child slots, numpy) and their inserts (the device hash table), the top levels,
  the canonical numbering (``finalize``) and the file's encoding; keys inserted per
  width and the key bytes handed to the device;
- the wall time, CPU time and peak RSS of the whole build.

Hash-table probes per key are not counted (the kernel keeps no counter).

    python bench/profile_build.py [--mesh stanford_bunny.obj] [--depth 15] [--json out.json]

It imports ``svdag_service`` from wherever ``PYTHONPATH`` points, so that the same script
profiles an older checkout (``PYTHONPATH=old/service:old/client:old/opencl``).
"""

from __future__ import annotations

import argparse
import functools
import json
import resource
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from paths import MESHES

TIMES: dict[str, float] = defaultdict(float)
CALLS: dict[str, int] = defaultdict(int)
COUNTS: dict[str, int] = defaultdict(int)
_LOCK = threading.Lock()
_DEPTH = threading.local()


def timed(
    owner: Any, name: str, label: str, count: Callable[..., dict[str, int]] | None = None
) -> None:
    """Wrap ``owner.name`` so that its time (outermost calls only, per thread) adds to
    ``TIMES[label]`` and ``count(*args)`` to ``COUNTS``; nothing if ``owner`` has no such
    function (an older checkout)."""
    original = getattr(owner, name, None)
    if original is None:
        return  # an older checkout without this step

    @functools.wraps(original)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        stack = getattr(_DEPTH, "labels", None)
        if stack is None:
            stack = _DEPTH.labels = []
        nested = label in stack
        stack.append(label)
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            spent = time.perf_counter() - t0
            stack.pop()
            with _LOCK:
                if not nested:
                    TIMES[label] += spent
                    CALLS[label] += 1
                for key, value in (count(*args) if count else {}).items():
                    COUNTS[key] += value

    setattr(owner, name, wrapper)


def install() -> None:
    from svdag import format as svdag_format
    from svdag_service.builder import nodetable, pipeline, reduce, voxelize

    vox = voxelize.BrickVoxelizer
    timed(voxelize, "bin_triangles", "voxelize: binning triangles to bricks")
    timed(vox, "prepare", "voxelize: brick set-up (host + setup kernel)")
    timed(vox, "_fill", "voxelize: voxelize kernel")
    timed(
        vox, "_collect_leaves", "voxelize: collect leaves (kernels + copies)",
        lambda self, n, **_: {"touched blocks": int(n)},
    )  # fmt: skip

    def leaves(self: Any, codes: Any, masks: Any, top: int) -> dict[str, int]:
        return {
            "bricks": 1,
            "svo leaves": int(codes.shape[0]),
            "leaf bytes to host": 12 * int(codes.shape[0]),
        }

    timed(reduce.DagReducer, "add_leaves", "reduce: bricks (leaf insert + ascent)", leaves)
    timed(reduce.DagReducer, "ascend", "reduce: ascent (host keys + interior inserts)")

    def keys(self: Any, batch: Any) -> dict[str, int]:
        w = int(self.width)
        return {
            f"keys inserted (width {w})": int(batch.shape[0]),
            "key bytes to device": 4 * w * int(batch.shape[0]),
        }

    timed(nodetable.DeviceNodeTable, "insert", "reduce: device hash inserts", keys)
    timed(nodetable.DeviceNodeTable, "_allocate", "reduce: hash table growth")
    timed(reduce.DagReducer, "finalize", "finalize: canonical numbering")
    timed(pipeline, "_ascend", "top levels + finalize")
    timed(svdag_format, "to_payload", "write: payload words")
    timed(pipeline, "encode_dag", "write: whole file")
    timed(svdag_format, "encode", "write: file bytes (format.encode)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mesh", default="stanford_bunny.obj")
    parser.add_argument("--depth", type=int, default=15)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    install()
    from svdag_service.builder.pipeline import BuildOptions, build_mesh

    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    result = build_mesh(MESHES / args.mesh, BuildOptions(depth=args.depth))
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu = usage.ru_utime - usage0.ru_utime + usage.ru_stime - usage0.ru_stime
    stats = result.stats
    report = {
        "mesh": args.mesh,
        "depth": args.depth,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "peak_rss_mb": round(usage.ru_maxrss / 1024),
        "stage_s": {k: round(v, 2) for k, v in stats["timings"].items()},
        "steps_s": {k: round(v, 2) for k, v in sorted(TIMES.items())},
        "calls": dict(sorted(CALLS.items())),
        "counts": dict(sorted(COUNTS.items())),
        "dag_nodes": stats["dag_nodes"],
        "svo_nodes": stats["svo_nodes"],
        "file_bytes": len(result.data),
    }
    print(
        f"{args.mesh} depth {args.depth}: wall {wall:.2f} s, CPU {cpu:.2f} s, "
        f"peak RSS {report['peak_rss_mb']} MB"
    )
    print("stages (the builder's timings):", report["stage_s"])
    width = max(len(k) for k in TIMES)
    for key, value in sorted(TIMES.items()):
        print(f"  {key:<{width}}  {value:8.2f} s  ({CALLS[key]} calls)")
    for key, value in sorted(COUNTS.items()):
        print(f"  {key:<{width}}  {value:,}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
