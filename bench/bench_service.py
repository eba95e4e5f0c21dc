"""Benchmark of the service on loopback, in one run.

1. ``GET /dag/{id}`` requests per second for a ~1 MB and a ~50 MB DAG with 32
   connections (``wrk``), against nginx (Debian's package, started here on
   loopback) serving the same files from the store directory.
2. ``POST /build`` acceptance latency (p50/p99) with 16 concurrent uploads of a
   2 MB mesh (``adis16480.stl``, each upload made unique by trailing blank lines).

nginx and wrk are installed with apt-get when missing (as root). The ~1 MB DAG is
built by the service from a real mesh; the ~50 MB one is a valid, minimal DAG of
random leaves written into the store through ``DagStore.put`` (crc checked),
because building a 50 MB DAG on two cores takes minutes.

Usage: ``.venv/bin/python bench/bench_service.py [--duration 10] [--api-processes 1]``
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from svdag.format import DagNodes, InteriorLevel, encode
from svdag_service.storage.store import DagStore

from paths import MESHES


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def ensure_tools() -> None:
    """Install Debian's nginx and wrk when missing."""
    missing = [pkg for pkg, exe in (("nginx", "nginx"), ("wrk", "wrk")) if not _which(exe)]
    if not missing:
        return
    if os.geteuid() != 0:
        sys.exit(f"bench_service: needs {missing}; run as root or apt-get install {missing}")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-q"], check=True, env=env, timeout=300)
    subprocess.run(
        ["apt-get", "install", "-y", "-q", "--no-install-recommends", *missing],
        check=True,
        env=env,
        timeout=600,
    )


def _which(exe: str) -> str | None:
    return shutil.which(exe) or next(
        (p for p in (f"/usr/sbin/{exe}", f"/usr/bin/{exe}") if os.path.exists(p)), None
    )


def synthetic_dag(target_bytes: int, seed: int = 1) -> bytes:
    """A valid minimal DAG of about ``target_bytes``: distinct random leaves, full parents."""
    rng = np.random.default_rng(seed)
    n_leaves = target_bytes // 13  # 8 bytes a leaf, ~4.6 bytes of parents per leaf
    leaves = np.unique(rng.integers(1, 2**63, size=n_leaves, dtype=np.int64).astype(np.uint64))
    rng.shuffle(leaves)
    levels: list[InteriorLevel] = []
    below = int(leaves.shape[0])
    while True:
        parents = -(-below // 8)
        counts = np.full(parents, 8, dtype=np.int64)
        counts[-1] = below - 8 * (parents - 1)
        masks = ((1 << counts) - 1).astype(np.uint8)
        levels.append(InteriorLevel(masks=masks, children=np.arange(below, dtype=np.uint32)))
        below = parents
        if parents == 1:
            break
    levels.reverse()
    dag = DagNodes(depth=len(levels) + 2, interior=levels, leaves=leaves)
    return encode(dag, voxels=dag.voxel_count(), origin=(0.0, 0.0, 0.0), voxel_size=1.0)


class Service:
    def __init__(self, data: Path, api_processes: int) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(data.parent / "service.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "svdag.cli",
                "serve",
                "--workers",
                "1",
                "--port",
                str(self.port),
                "--data",
                str(data),
                "--api-processes",
                str(api_processes),
            ],
            env={**os.environ, "SVDAG_LOG_LEVEL": "warning"},
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        for _ in range(300):
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise RuntimeError("the service did not get ready in 60 s")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


class Nginx:
    def __init__(self, root: Path, workdir: Path, processes: int) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        conf = workdir / "nginx.conf"
        conf.write_text(
            f"""user root;
worker_processes {processes};
pid {workdir}/nginx.pid;
error_log {workdir}/nginx-error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    keepalive_requests 1000000;
    default_type application/octet-stream;
    server {{
        listen 127.0.0.1:{self.port};
        root {root};
        location / {{ add_header Cache-Control "public, max-age=31536000, immutable"; }}
    }}
}}
"""
        )
        exe = _which("nginx") or "nginx"
        self.proc = subprocess.Popen(
            [exe, "-p", str(workdir), "-c", str(conf), "-g", "daemon off;"],
            stderr=subprocess.DEVNULL,
        )
        for _ in range(100):
            try:
                httpx.get(self.url + "/", timeout=1)
                return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError("nginx did not start")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGQUIT)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def wrk(url: str, connections: int, duration: int, threads: int = 2) -> dict[str, Any]:
    exe = _which("wrk") or "wrk"
    out = subprocess.run(
        [exe, f"-t{threads}", f"-c{connections}", f"-d{duration}s", "--latency", url],
        capture_output=True,
        text=True,
        check=True,
        timeout=duration + 60,
    ).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    errors = re.search(r"Socket errors:.*", out)
    return {
        "rps": rps,
        "transfer": re.search(r"Transfer/sec:\s+(\S+)", out).group(1),  # type: ignore[union-attr]
        "non_2xx": int(bad.group(1)) if bad else 0,
        "socket_errors": errors.group(0) if errors else "",
    }


async def upload_latencies(url: str, mesh: bytes, concurrency: int, total: int) -> list[float]:
    """Seconds from request to 202 of ``total`` unique uploads, ``concurrency`` at a time."""
    sem = asyncio.Semaphore(concurrency)
    latencies: list[float] = []
    async with httpx.AsyncClient(base_url=url, timeout=120) as client:

        async def one(i: int) -> None:
            body = mesh + b"\n" * (i + 1)
            async with sem:
                t = time.perf_counter()
                r = await client.post(
                    "/build", files={"mesh": ("adis16480.stl", body)}, data={"depth": "5"}
                )
                latencies.append(time.perf_counter() - t)
                if r.status_code not in (200, 202):
                    raise RuntimeError(f"upload {i}: {r.status_code} {r.text}")

        await asyncio.gather(*(one(i) for i in range(total)))
    return latencies


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[k]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=10, help="seconds per wrk run")
    parser.add_argument("--connections", type=int, default=32)
    parser.add_argument("--api-processes", type=int, default=1, help="uvicorn and nginx workers")
    parser.add_argument("--uploads", type=int, default=64, help="uploads in the POST test")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args()
    ensure_tools()
    work = Path(tempfile.mkdtemp(prefix="svdag-bench-"))
    data = work / "data"
    results: dict[str, Any] = {
        "cpus": os.cpu_count(),
        "connections": args.connections,
        "duration_s": args.duration,
        "api_processes": args.api_processes,
    }
    service = Service(data, args.api_processes)
    nginx: Nginx | None = None
    try:
        r = httpx.post(
            service.url + "/build",
            files={"mesh": ("teapot.obj", (MESHES / "teapot.obj").read_bytes())},
            data={"depth": "10"},
            timeout=60,
        )
        small_id = r.json()["id"]
        for _ in range(600):
            job = httpx.get(f"{service.url}/jobs/{small_id}").json()
            if job["status"] in ("done", "failed"):
                break
            time.sleep(0.2)
        assert job["status"] == "done", job
        big = synthetic_dag(50 * 10**6)
        big_id = hashlib.sha256(b"bench-50MB").hexdigest()
        store = DagStore(data / "dags", data / "tmp")
        store.put(big_id, big, {"id": big_id, "stats": {}, "options": {"synthetic": True}})
        files = {"1MB": store.get(small_id), "50MB": store.get(big_id)}
        nginx = Nginx(data / "dags", work, args.api_processes)
        for label, stored in files.items():
            assert stored is not None
            rel = stored.path.relative_to(data / "dags")
            a = httpx.get(f"{service.url}/dag/{stored.id}").content
            b = httpx.get(f"{nginx.url}/{rel}").content
            assert a == b
            assert len(a) == stored.size
            svc = wrk(f"{service.url}/dag/{stored.id}", args.connections, args.duration)
            ngx = wrk(f"{nginx.url}/{rel}", args.connections, args.duration)
            results[f"get_{label}"] = {
                "bytes": stored.size,
                "service": svc,
                "nginx": ngx,
                "ratio": svc["rps"] / ngx["rps"],
            }
        nginx.stop()
        nginx = None
        mesh = (MESHES / "adis16480.stl").read_bytes()
        lat = asyncio.run(upload_latencies(service.url, mesh, 16, args.uploads))
        results["post_build"] = {
            "mesh_bytes": len(mesh),
            "concurrency": 16,
            "uploads": len(lat),
            "p50_ms": 1000 * statistics.median(lat),
            "p99_ms": 1000 * percentile(lat, 99),
            "max_ms": 1000 * max(lat),
        }
    finally:
        if nginx is not None:
            nginx.stop()
        service.stop()
        shutil.rmtree(work, ignore_errors=True)
    for label in ("1MB", "50MB"):
        g = results[f"get_{label}"]
        print(
            f"GET /dag {label:>4} ({g['bytes']} B): service {g['service']['rps']:9.1f} req/s  "
            f"nginx {g['nginx']['rps']:9.1f} req/s  ratio {g['ratio']:.0%}"
        )
    p = results["post_build"]
    print(
        f"POST /build ({p['mesh_bytes']} B, 16 concurrent, {p['uploads']} uploads): "
        f"p50 {p['p50_ms']:.0f} ms  p99 {p['p99_ms']:.0f} ms"
    )
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
