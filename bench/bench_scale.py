"""Builds per minute with 1, 2 and 3 workers on one Redis queue (this machine, loopback).

For each worker count: a fresh data directory and Redis database, one API process
(``svdag serve --workers 0``) and N ``svdag worker`` processes, all started and
warmed up (OpenCL programs loaded) before the clock starts. Then a mixed set of
shared meshes and depths is submitted at once (each upload made unique by trailing
newlines, so nothing is a cache hit) and the clock stops when the last job is done.
Also reported: the mean build time inside the workers (the build-duration
histogram of ``/metrics``), which grows as workers share the cores.

Debian's ``redis-server`` is installed with apt-get when missing (as root) and
started on a free loopback port.

Usage: ``.venv/bin/python bench/bench_scale.py [--workers 1,2,3] [--rounds 3]``
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from svdag_service.jobs.redis_state import RedisJobState

from paths import MESHES

# (mesh, depth): small to medium builds of every shared mesh type.
MIX = [
    ("suzanne.obj", 10),
    ("teapot.obj", 10),
    ("fandisk.obj", 10),
    ("stanford_bunny.obj", 11),
    ("sponza_decimated.obj", 10),
    ("adis16480.stl", 10),
]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def ensure_redis() -> str:
    """The path of ``redis-server``, installing Debian's package when missing."""
    found = shutil.which("redis-server")
    if found:
        return found
    if os.geteuid() != 0:
        sys.exit("bench_scale: needs redis-server; run as root or apt-get install redis-server")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-q"], env=env, check=True)
    subprocess.run(["apt-get", "install", "-y", "-q", "redis-server"], env=env, check=True)
    found = shutil.which("redis-server")
    if not found:
        sys.exit("bench_scale: redis-server still missing after apt-get install")
    return found


class Cluster:
    """One API and ``n`` workers on a Redis database and a data directory."""

    def __init__(self, work: Path, redis_url: str, n: int) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.state = RedisJobState(redis_url)
        self.state.r.flushdb()
        self.env = {
            **os.environ,
            "SVDAG_DATA": str(work / "data"),
            "SVDAG_QUEUE_URL": redis_url,
            "SVDAG_LOG_LEVEL": "warning",
            "SVDAG_QUEUE_POLL_SECONDS": "0.1",
        }
        self.logs = open(work / "logs.txt", "ab")  # noqa: SIM115
        self.api = self._spawn("serve", "--workers", "0", "--port", str(self.port))
        self.workers = [self._spawn("worker") for _ in range(n)]

    def _spawn(self, *args: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-m", "svdag.cli", *args],
            env=self.env,
            stdout=self.logs,
            stderr=subprocess.STDOUT,
        )

    def wait_ready(self, timeout: float = 120) -> None:
        pids = {p.pid for p in self.workers}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            seen = {w.pid for w in self.state.live_workers(0.0) if w.device}
            try:
                up = httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200
            except httpx.TransportError:
                up = False
            if up and pids <= seen:
                return
            time.sleep(0.2)
        raise RuntimeError("the cluster did not get ready")

    def close(self) -> None:
        for proc in [*self.workers, self.api]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in [*self.workers, self.api]:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        self.logs.close()


def run_once(work: Path, redis_url: str, n: int, rounds: int) -> tuple[int, float, float]:
    """(builds, wall seconds, mean build seconds in the workers) with ``n`` workers."""
    cluster = Cluster(work, redis_url, n)
    try:
        cluster.wait_ready()
        uploads = []
        for r in range(rounds):
            for i, (mesh, depth) in enumerate(MIX):
                content = (MESHES / mesh).read_bytes() + b"\n" * (1 + r * len(MIX) + i)
                uploads.append((mesh, content, depth))
        with httpx.Client(base_url=cluster.url, timeout=120) as http:

            def submit(item: tuple[str, bytes, int]) -> str:
                name, content, depth = item
                r = http.post("/build", files={"mesh": (name, content)}, data={"depth": str(depth)})
                r.raise_for_status()
                return str(r.json()["id"])

            start = time.monotonic()
            with ThreadPoolExecutor(8) as pool:
                ids = list(pool.map(submit, uploads))
            pending = set(ids)
            deadline = start + 1800
            while pending and time.monotonic() < deadline:
                for job_id in list(pending):
                    job = cluster.state.get(job_id)
                    if job is not None and job.status in ("done", "failed"):
                        if job.status == "failed":
                            raise RuntimeError(f"build {job_id} failed: {job.error}")
                        pending.discard(job_id)
                time.sleep(0.05)
            wall = time.monotonic() - start
            text = http.get("/metrics").text
        s = re.search(r'^svdag_build_duration_seconds_sum\{outcome="done"\} (\S+)$', text, re.M)
        c = re.search(r'^svdag_build_duration_seconds_count\{outcome="done"\} (\S+)$', text, re.M)
        mean = float(s.group(1)) / float(c.group(1)) if s and c else float("nan")
        return len(ids), wall, mean
    finally:
        cluster.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="1,2,3", help="worker counts, comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="copies of the mix per run")
    args = parser.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    exe = ensure_redis()
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="svdag-bench-scale-") as tmp:
        work = Path(tmp)
        redis = subprocess.Popen(
            [exe, "--bind", "127.0.0.1", "--port", str(port), "--dir", tmp, "--save", ""],
            stdout=subprocess.DEVNULL,
        )
        try:
            time.sleep(0.5)
            mix = ", ".join(f"{m} d{d}" for m, d in MIX)
            print(f"mix ({args.rounds}x): {mix}; {os.cpu_count()} CPUs")
            print(f"load average before: {os.getloadavg()[0]:.2f} (other work skews the table)")
            print(
                f"{'workers':>7} {'builds':>6} {'wall s':>7} {'builds/min':>10} "
                f"{'speed-up':>8} {'mean build s':>12} {'load 1m':>7}"
            )
            base = None
            for i, n in enumerate(counts):
                run = work / f"w{n}"
                run.mkdir()
                builds, wall, mean = run_once(
                    run, f"redis://127.0.0.1:{port}/{i + 1}", n, args.rounds
                )
                rate = builds / wall * 60
                base = base or rate
                print(
                    f"{n:>7} {builds:>6} {wall:>7.1f} {rate:>10.1f} {rate / base:>8.2f} "
                    f"{mean:>12.2f} {os.getloadavg()[0]:>7.2f}",
                    flush=True,
                )
        finally:
            redis.terminate()
            redis.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
