"""The compose stack of ``docker/compose.yaml`` under test: up, down, its containers.

One project (:data:`PROJECT`) with the images the tests built, the API published on a
free loopback port and the key folder a test made; its containers are found by service
through ``docker-compose ps``, a job's worker container by the host name in the job's
Redis record (a worker's id is ``hostname:pid:...``; a container's host name is its id).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import httpx

from tests.live_service import STARTUP_SECONDS, free_port

from .engine import Docker

PROJECT = "svdage2e"
"""Fixed, so that a run removes what an interrupted one left (containers, volumes)."""

FIGURES: dict[str, str] = {}
"""Figures of the run (sizes, seconds), printed at its end."""


class Stack:
    """``docker-compose -p PROJECT -f docker/compose.yaml`` with this test's variables."""

    def __init__(self, docker: Docker, compose_file: Path, images: dict[str, str], keys: Path):
        self.docker = docker
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.args = ["-p", PROJECT, "-f", str(compose_file)]
        self.env = {**images, "API_PORT": f"127.0.0.1:{self.port}", "KEYS_DIR": str(keys)}

    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> str:
        return self.docker.compose([*self.args, *args], self.env, timeout, check).stdout

    def up(self) -> float:
        """``up -d`` (the images exist: nothing is built) and wait for ``/readyz``; returns
        the seconds from ``up`` to ready."""
        start = time.monotonic()
        self.compose("up", "-d", "--no-build")
        self.wait_ready()
        return time.monotonic() - start

    def down(self, volumes: bool = False) -> None:
        self.compose("down", *(["--volumes"] if volumes else []), "--timeout", "30")

    def containers(self, service: str) -> list[str]:
        """The ids of the running containers of ``service``."""
        return self.compose("ps", "-q", service).split()

    def inspect(self, container: str) -> dict[str, Any]:
        out = self.docker.run("inspect", container).stdout
        doc: dict[str, Any] = json.loads(out)[0]
        return doc

    def wait_ready(self, timeout: float = STARTUP_SECONDS) -> None:
        deadline = time.monotonic() + timeout
        while not self._ready():
            if time.monotonic() > deadline:
                raise AssertionError(f"/readyz not 200 in {timeout:.0f} s\n{self.logs()}")
            time.sleep(0.5)

    def _ready(self) -> bool:
        try:
            return httpx.get(f"{self.url}/readyz", timeout=10).status_code == 200
        except httpx.TransportError:
            return False

    def wait_healthy(self, container: str, timeout: float = STARTUP_SECONDS) -> float:
        """Wait until ``docker inspect`` shows the container's health check ``healthy``."""
        start = time.monotonic()
        while self.inspect(container)["State"]["Health"]["Status"] != "healthy":
            if time.monotonic() - start > timeout:
                raise AssertionError(f"{container} not healthy in {timeout:.0f} s")
            time.sleep(1)
        return time.monotonic() - start

    def redis(self, *command: str) -> str:
        """``redis-cli COMMAND`` in the Redis container (Redis is published nowhere)."""
        return self.compose("exec", "-T", "redis", "redis-cli", "--raw", *command).strip()

    def job_worker(self, job_id: str) -> str:
        """The host name (a container id) of the worker holding ``job_id``."""
        return self.redis("HGET", f"svdag:job:{job_id}", "worker").split(":")[0]

    def job_history(self, job_id: str) -> list[dict[str, Any]]:
        lines = self.redis("LRANGE", f"svdag:job:{job_id}:log", "0", "-1").splitlines()
        return [json.loads(line) for line in lines if line]

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "40", check=False)[-8000:]
