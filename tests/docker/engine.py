"""A Docker engine for the container tests: Debian's packages, the client, ``dockerd``.

:func:`install` brings Debian's ``docker.io``, ``docker-compose`` and ``debootstrap``
where a command is missing; :func:`engine` uses the engine that answers, or starts
``dockerd`` and stops it afterwards. Neither ever skips: an engine that cannot start
(no root, no apt-get, a kernel without what ``dockerd`` needs) fails the test, saying why.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest

PACKAGES = {
    "dockerd": "docker.io",
    "docker-compose": "docker-compose",
    "debootstrap": "debootstrap",
}
"""The commands the tests run, by the Debian package that brings each."""

START_SECONDS = 120
"""Longest wait for a ``dockerd`` this module started to answer."""


def _which(command: str) -> str | None:
    return shutil.which(command, path=os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin"]))


def install() -> None:
    """Install the Debian packages of the commands that are missing (as root, apt-get)."""
    missing = sorted({pkg for cmd, pkg in PACKAGES.items() if _which(cmd) is None})
    if not missing:
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.fail(f"{', '.join(missing)} missing, and installing needs root and apt-get")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    apt = ["apt-get", "-o", "DPkg::Lock::Timeout=600", "-q"]
    subprocess.run([*apt, "update"], env=env, capture_output=True, timeout=900, check=False)
    done = subprocess.run(
        [*apt, "install", "-y", "--no-install-recommends", *missing],
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )
    if done.returncode != 0:
        pytest.fail(f"apt-get install {' '.join(missing)} failed:\n{done.stderr[-3000:]}")


class Docker:
    """The ``docker`` and ``docker-compose`` commands, run with BuildKit on."""

    def __init__(self) -> None:
        # Debian's docker.io client has BuildKit built in; a newer client elsewhere on the
        # PATH may lack the buildx plugin that its BuildKit needs.
        client = "/usr/bin/docker" if Path("/usr/bin/docker").exists() else _which("docker")
        compose = _which("docker-compose")
        if client is None or compose is None:
            pytest.fail("no docker or docker-compose command after installing docker.io")
        self.client, self.compose_command = client, compose
        self.env = {**os.environ, "DOCKER_BUILDKIT": "1"}

    def run(
        self,
        *args: str,
        timeout: float = 300,
        check: bool = True,
        env: dict[str, str] | None = None,
    ) -> subprocess.CompletedProcess[str]:
        """``docker ARGS``; a failure with ``check`` fails the test with its output."""
        return self._run([self.client, *args], timeout, check, env)

    def compose(
        self, args: Sequence[str], env: dict[str, str], timeout: float = 600, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        """``docker-compose ARGS`` with the variables ``env`` added."""
        return self._run([self.compose_command, *args], timeout, check, env)

    def _run(
        self, argv: list[str], timeout: float, check: bool, env: dict[str, str] | None
    ) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(
            argv,
            env={**self.env, **(env or {})},
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
        if check and done.returncode != 0:
            pytest.fail(
                f"{' '.join(argv[:6])} ... exited {done.returncode}:\n"
                f"{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
            )
        return done

    def answers(self) -> bool:
        """Whether an engine answers on the client's socket."""
        return (
            self.run("info", "--format", "{{.ServerVersion}}", timeout=60, check=False).returncode
            == 0
        )


@contextmanager
def engine(workdir: Path) -> Iterator[Docker]:
    """A :class:`Docker` whose engine answers: the one running, or a ``dockerd`` started
    here (logging to ``workdir/dockerd.log``) and stopped on exit."""
    install()
    docker = Docker()
    if docker.answers():
        yield docker
        return
    dockerd = _which("dockerd")
    if dockerd is None or os.geteuid() != 0:
        pytest.fail("no Docker engine runs, and starting dockerd needs root and docker.io")
    log = workdir / "dockerd.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [dockerd, "--pidfile", str(workdir / "dockerd.pid")],
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        _wait_answering(docker, proc, log)
        yield docker
    finally:
        _stop(proc)


def _wait_answering(docker: Docker, proc: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + START_SECONDS
    while not docker.answers():
        if proc.poll() is not None or time.monotonic() > deadline:
            tail = log.read_text(errors="replace")[-4000:]
            pytest.fail(
                "dockerd could not start here (it needs root, cgroups, overlayfs and "
                f"iptables); its log ends:\n{tail}"
            )
        time.sleep(1)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (dockerd stops its containers and containerd), SIGKILL after a minute."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(30)
