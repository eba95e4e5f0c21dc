"""DAG.load at scale: load time and memory per depth, queries on the mapped file, and the
bytes open_remote transfers for point queries (``make bench-reader``).

Each load runs in a subprocess of its own: wall and CPU seconds of ``DAG.load(path)``,
the peak resident set (VmHWM, mapped file pages included) and the peak of anonymous
memory (RssAnon sampled every 5 ms: the memory beyond the mapped pages). ``--old PATH``
also measures the reader of another checkout (its ``client`` folder first on the path),
e.g. a ``git worktree`` of the commit before the mapped reader.

    python bench/bench_reader.py --files /tmp/m1/bunny_{12..16}.svdag [--old /tmp/m1/old]
        [--rays 1000000 --ray-file bunny_14.svdag] [--contains 1000000]
        [--remote-depth 15]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from paths import MESHES, ROOT

_CHILD = r"""
import json, sys, threading, time, resource
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
    return 0
peak = [0]
done = threading.Event()
def sample():
    while not done.is_set():
        peak[0] = max(peak[0], status("RssAnon:"))
        time.sleep(0.005)
import numpy as np
from svdag import DAG
try:
    from svdag import _fast
    _fast.available()
    warm = DAG.load(sys.argv[2])  # load the compiled code from numba's cache
    g = warm.grid
    warm.contains([np.asarray(g.origin) + g.voxel_size * warm.resolution / 2])
except ImportError:
    pass
base = status("RssAnon:")
threading.Thread(target=sample, daemon=True).start()
t0, c0 = time.perf_counter(), time.process_time()
dag = DAG.load(sys.argv[1])
t1, c1 = time.perf_counter(), time.process_time()
done.set()
out = {"load_s": t1 - t0, "cpu_s": c1 - c0, "hwm": status("VmHWM:"),
       "anon_peak": max(peak[0], status("RssAnon:")) - base, "file": status("RssFile:")}
n = int(sys.argv[3])
if n:
    g = dag.grid
    unit = np.random.default_rng(0).random((n, 3))
    pts = np.asarray(g.origin) + g.voxel_size * dag.resolution * unit
    t0, c0 = time.perf_counter(), time.process_time()
    hits = int(dag.contains(pts).sum())
    out.update(contains_s=time.perf_counter() - t0, contains_cpu_s=time.process_time() - c0,
               contains_hits=hits,
               anon_after_contains=status("RssAnon:") - base)
print(json.dumps(out))
"""

_RAYS = r"""
import json, sys, time
import numpy as np
from svdag import DAG, _fast
dag = DAG.load(sys.argv[1]); m = int(sys.argv[2]); g = dag.grid; n = dag.resolution
rng = np.random.default_rng(0)
# a camera 2 grid sides from the centre, looking at it, 60 degrees field of view
side = int(np.sqrt(m)); u = (np.arange(side) + 0.5) / side * 2 - 1
x, y = np.meshgrid(u, u); c = np.asarray(g.origin) + g.voxel_size * n / 2
eye = c + np.array([0.3, 0.4, -2.0]) * g.voxel_size * n
f = (c - eye) / np.linalg.norm(c - eye); r = np.cross(f, [0, 1, 0]); r /= np.linalg.norm(r)
up = np.cross(r, f); t = np.tan(np.radians(30))
d = f + t * (x.reshape(-1, 1) * r + y.reshape(-1, 1) * up)
out = {"rays": int(d.shape[0]), "compiled": _fast.available()}
# numpy: every 10th ray of the picture (the first rows all miss); each walk timed 3 times
# (the first run also maps the pages it reads), the best and the first reported
for name, compiled in (("compiled", True), ("numpy", False)):
    if compiled and not _fast.available():
        continue
    rays = d if compiled else d[::10]
    k = rays.shape[0]
    dag._raycast(eye, d[:1000], np.inf, compiled=compiled)
    runs = []
    for _ in range(3):
        t0 = time.perf_counter(); c0 = time.process_time()
        tt, vv = dag._raycast(eye, rays, np.inf, compiled=compiled)
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    dt, cpu = min(runs)
    out[name] = {"rays": k, "s": dt, "cpu_s": cpu, "mrays_s": k / dt / 1e6,
                 "mrays_per_cpu_s": k / cpu / 1e6, "first_s": runs[0][0],
                 "hits": int(np.isfinite(tt).sum())}
print(json.dumps(out))
"""


def run(code: str, args: list[str], old: Path | None = None) -> dict[str, object]:
    env = dict(os.environ)
    if old is not None:
        env["PYTHONPATH"] = str(old / "client")
    done = subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, check=False
    )
    if done.returncode:
        return {"error": done.stderr.strip().splitlines()[-1] if done.stderr else "failed"}
    result: dict[str, object] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def mb(n: object) -> str:
    return f"{int(n) / 1e6:,.0f} MB" if isinstance(n, int) else "-"


def loads(files: list[Path], old: Path | None, contains: int) -> None:
    print("| file | MB | reader | load s (cpu s) | peak RSS | peak anon (beyond the map) |")
    print("| --- | ---: | --- | ---: | ---: | ---: |")
    for path in files:
        size = path.stat().st_size
        for name, where in (("mapped", None), ("old", old)):
            if name == "old" and old is None:
                continue
            r = run(
                _CHILD, [str(path), str(files[0]), str(contains if name == "mapped" else 0)], where
            )
            if "error" in r:
                print(f"| {path.name} | {size / 1e6:,.0f} | {name} | {r['error']} | | |")
                continue
            print(
                f"| {path.name} | {size / 1e6:,.0f} | {name} | {r['load_s']:.2f} "
                f"({r['cpu_s']:.2f}) | {mb(r['hwm'])} | {mb(r['anon_peak'])} |"
            )
            if "contains_s" in r:
                print(f"|  | | {contains:,} contains: {r['contains_s']:.2f} s "
                      f"({r['contains_cpu_s']:.2f} cpu s), anon after "
                      f"{mb(r['anon_after_contains'])} | | | |")  # fmt: skip


def remote_bytes(depth: int, queries: int) -> None:
    """open_remote's transfer for ``queries`` contains of the bunny at ``depth`` on a live
    service (built there: minutes at depth 15)."""
    sys.path.insert(0, str(ROOT))
    import numpy as np

    import svdag
    from tests.live_service import Service

    with tempfile.TemporaryDirectory() as tmp:
        service = Service(Path(tmp) / "data", {"SVDAG_MAX_DEPTH": str(depth)})
        try:
            service.start_api(workers=1, timeout=600)
            with svdag.Client(service.url, cache_dir=False) as client:
                job = client.build(MESHES / "stanford_bunny.obj", depth=depth, wait=False)
                job.wait(timeout=3600)
                remote = svdag.open_remote(job.id, client=client)
                head = remote.bytes_transferred
                rng = np.random.default_rng(0)
                g = remote.grid
                pts = np.asarray(g.origin) + g.voxel_size * remote.resolution * rng.random(
                    (queries, 3)
                )
                hits = int(remote.contains(pts).sum())
                size = 16 + sum(4 * lv.words for lv in remote.levels)
                print(
                    f"open_remote, bunny depth {depth} ({size / 1e6:,.0f} MB payload): header "
                    f"{head:,} bytes; {queries:,} contains ({hits} inside) cost "
                    f"{remote.bytes_transferred - head:,} bytes in {remote.requests - 1} "
                    f"range requests"
                )
        finally:
            service.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--files", nargs="*", type=Path, default=[])
    ap.add_argument("--old", type=Path, help="a checkout whose client/ holds the old reader")
    ap.add_argument("--contains", type=int, default=1_000_000)
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--ray-file", type=Path)
    ap.add_argument("--remote-depth", type=int, default=0)
    ap.add_argument("--remote-queries", type=int, default=1000)
    args = ap.parse_args()
    info = Path("/proc/cpuinfo").read_text().splitlines()
    cpu = next((ln.split(":", 1)[1].strip() for ln in info if "model name" in ln), "?")
    print(f"CPU: {cpu}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f}")
    if args.files:
        loads(args.files, args.old, args.contains)
    if args.ray_file:
        print(json.dumps(run(_RAYS, [str(args.ray_file), str(args.rays)])))
    if args.remote_depth:
        remote_bytes(args.remote_depth, args.remote_queries)


if __name__ == "__main__":
    main()
