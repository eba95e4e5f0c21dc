"""Mixed load on loopback: N concurrent clients for T seconds against ``svdag serve``.

Each client loops over a mix of requests (weights in ``MIX``): uploads of small unique
meshes (suzanne at depth 5, each made unique by a comment: real builds for the worker),
``GET /jobs/{id}``, ``GET /dag/{id}`` of a stored DAG, ``POST /dag/{id}/rays`` with
1,000 random rays (``.npy``), and ``GET /dag/{id}/render.png`` at 160x120 from a new
angle each time (cache misses: real renders). Rate limits are off for the run (one
client address would hit them); the other limits are the service's defaults.

Prints requests served per kind, the status codes, p50/p99 latency, the number of 5xx
answers (the goal is 0) and the API process's peak RSS (VmHWM).

Usage: ``.venv/bin/python bench/bench_load.py [--clients 64] [--seconds 60]``
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import httpx
import numpy as np

from paths import MESHES

MIX = {"upload": 1, "job": 3, "dag": 3, "rays": 2, "render": 1}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def start_service(data: Path, port: int) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "SVDAG_DATA": str(data),
        "SVDAG_RATE_BUILD": "0",
        "SVDAG_RATE_RAYS": "0",
        "SVDAG_RATE_RENDER": "0",
        "SVDAG_LOG_LEVEL": "warning",
        "SVDAG_TEST_RAYS": "20000",
    }
    cmd = [sys.executable, "-m", "svdag.cli", "serve", "--workers", "1", "--port", str(port)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)


def api_pid(serve: subprocess.Popen[bytes]) -> int:
    """``svdag serve`` runs the API in its own process (the workers are its children)."""
    return serve.pid


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def rays_npy(rng: np.random.Generator, n: int = 1000) -> bytes:
    origins = rng.uniform(-3.0, 3.0, (n, 3)) + np.array([-2.5, 1.25, 4.1])  # about suzanne
    directions = rng.normal(size=(n, 3))
    buf = io.BytesIO()
    np.save(buf, np.hstack([origins, directions]).astype(np.float32))
    return buf.getvalue()


async def wait_ready(http: httpx.AsyncClient, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if (await http.get("/readyz")).status_code == 200:
                return
        except httpx.TransportError:
            pass
        await asyncio.sleep(0.2)
    raise SystemExit("bench_load: the service did not get ready")


async def seed_dag(http: httpx.AsyncClient, mesh: bytes) -> str:
    r = await http.post("/build", files={"mesh": ("s.obj", mesh)}, data={"depth": "8"})
    dag_id = str(r.json()["id"])
    while (await http.get(f"/jobs/{dag_id}")).json()["status"] not in ("done", "failed"):
        await asyncio.sleep(0.2)
    return dag_id


class Load:
    """The clients' shared tallies."""

    def __init__(self, mesh: bytes, dag_id: str) -> None:
        self.mesh, self.dag_id = mesh, dag_id
        self.latency: dict[str, list[float]] = defaultdict(list)
        self.status: Counter[tuple[str, int]] = Counter()
        self.errors: Counter[str] = Counter()
        self.jobs: list[str] = []

    async def one(self, http: httpx.AsyncClient, kind: str, rng: np.random.Generator) -> None:
        started = time.perf_counter()
        try:
            r = await self._send(http, kind, rng)
        except httpx.HTTPError as exc:
            self.errors[f"{kind}: {type(exc).__name__}"] += 1
            return
        self.latency[kind].append(time.perf_counter() - started)
        self.status[(kind, r.status_code)] += 1
        if kind == "upload" and r.status_code in (200, 202):
            self.jobs.append(r.json()["id"])

    async def _send(
        self, http: httpx.AsyncClient, kind: str, rng: np.random.Generator
    ) -> httpx.Response:
        if kind == "upload":
            unique = self.mesh + f"\n# load {time.time_ns()} {rng.integers(1 << 62)}\n".encode()
            return await http.post("/build", files={"mesh": ("s.obj", unique)}, data={"depth": "5"})
        if kind == "job":
            job = random.choice(self.jobs) if self.jobs else self.dag_id
            return await http.get(f"/jobs/{job}")
        if kind == "dag":
            return await http.get(f"/dag/{self.dag_id}")
        if kind == "rays":
            return await http.post(
                f"/dag/{self.dag_id}/rays",
                content=rays_npy(rng),
                headers={"Content-Type": "application/x-npy"},
            )
        azimuth = float(rng.uniform(0, 360))
        return await http.get(
            f"/dag/{self.dag_id}/render.png",
            params={"width": 160, "height": 120, "azimuth": f"{azimuth:.2f}"},
        )


async def client(load: Load, http: httpx.AsyncClient, until: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    kinds = [k for k, w in MIX.items() for _ in range(w)]
    while time.monotonic() < until:
        await load.one(http, kinds[int(rng.integers(len(kinds)))], rng)


def report(load: Load, seconds: float, clients: int, peak: float) -> None:
    total = sum(load.status.values())
    fives = sum(n for (_, code), n in load.status.items() if code >= 500)
    every = [t for ts in load.latency.values() for t in ts]
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores")
    print(
        f"{clients} clients, {seconds:.0f} s: {total} requests answered ({total / seconds:.1f}/s)"
    )
    for kind in MIX:
        ts = sorted(load.latency[kind])
        if not ts:
            continue
        codes = {c: n for (k, c), n in sorted(load.status.items()) if k == kind}
        p99 = ts[min(len(ts) - 1, int(0.99 * len(ts)))]
        print(f"  {kind:7s} {len(ts):6d}  p50 {statistics.median(ts) * 1e3:8.1f} ms  "
              f"p99 {p99 * 1e3:8.1f} ms  statuses {codes}")  # fmt: skip
    every.sort()
    p99_all = every[min(len(every) - 1, int(0.99 * len(every)))] if every else float("nan")
    print(f"all: p99 {p99_all * 1e3:.1f} ms; 5xx answers: {fives}; transport errors: "
          f"{dict(load.errors) or 0}; API peak RSS {peak:.0f} MiB")  # fmt: skip


async def run(args: argparse.Namespace) -> int:
    data = Path(tempfile.mkdtemp(prefix="svdag-load-")) / "data"
    port = free_port()
    serve = start_service(data, port)
    limits = httpx.Limits(max_connections=args.clients, max_keepalive_connections=args.clients)
    try:
        async with httpx.AsyncClient(
            base_url=f"http://127.0.0.1:{port}", timeout=120, limits=limits
        ) as http:
            await wait_ready(http)
            mesh = (MESHES / "suzanne.obj").read_bytes()
            load = Load(mesh, await seed_dag(http, mesh))
            until = time.monotonic() + args.seconds
            await asyncio.gather(*(client(load, http, until, i) for i in range(args.clients)))
        report(load, args.seconds, args.clients, peak_rss_mib(api_pid(serve)))
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.wait(60)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=60.0)
    return asyncio.run(run(parser.parse_args()))


if __name__ == "__main__":
    sys.exit(main())
