"""Fixtures of the container tests: the engine, the images, a key folder, the stack.

The images are built once a session (the engine's build cache makes a second run
fast), the stack comes up once for the module and goes down with its volumes at the
end; the figures (image size, build and start-up times) are printed after the run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from .engine import Docker, engine
from .images import build_svdag, export_head, python_base, redis_image
from .stack import FIGURES, Stack


@dataclass(frozen=True)
class Images:
    """What the session built: the images by compose variable, and the exported tree."""

    svdag: str
    redis: str
    base: str
    tree: Path
    commit: str


@pytest.fixture(scope="session")
def docker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Docker]:
    with engine(tmp_path_factory.mktemp("dockerd")) as d:
        yield d


@pytest.fixture(scope="session")
def images(docker: Docker, tmp_path_factory: pytest.TempPathFactory) -> Images:
    tree = tmp_path_factory.mktemp("tree")
    commit = export_head(tree)
    start = time.monotonic()
    base = python_base(docker)
    FIGURES["base ready (s)"] = f"{time.monotonic() - start:.1f}"  # debootstrap, if made
    tag = "svdag-e2e/svdag:latest"
    previous = _image_id(docker, tag)
    FIGURES["build (s)"] = f"{build_svdag(docker, tree, base, tag):.1f}"
    if previous and previous != _image_id(docker, tag):
        docker.run("rmi", previous, check=False)  # the previous run's image, untagged now
    size = int(docker.run("image", "inspect", "--format", "{{.Size}}", tag).stdout)
    FIGURES["image (MB)"] = f"{size / 1e6:.0f}"
    FIGURES["base"] = base
    start = time.monotonic()
    redis = redis_image(docker, base)
    FIGURES["redis image ready (s)"] = f"{time.monotonic() - start:.1f}"
    return Images(tag, redis, base, tree, commit)


def _image_id(docker: Docker, tag: str) -> str | None:
    done = docker.run("image", "inspect", "--format", "{{.Id}}", tag, check=False)
    return done.stdout.strip() if done.returncode == 0 else None


def keys_command(folder: Path, *args: str) -> str:
    """``svdag keys ARGS`` on the host, on ``folder/keys.json``; returns its stdout."""
    done = subprocess.run(
        [sys.executable, "-m", "svdag.cli", "keys", *args],
        env={**os.environ, "SVDAG_KEYS_FILE": str(folder / "keys.json")},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The key folder the API mounts (README's steps: add, then chmod 0644) and an admin key."""
    folder = tmp_path_factory.mktemp("keys")
    key = keys_command(folder, "add", "e2e", "--scopes", "read,build,admin")
    folder.chmod(0o755)
    (folder / "keys.json").chmod(0o644)
    return folder, key


@pytest.fixture(scope="module")
def stack(docker: Docker, images: Images, keys: tuple[Path, str]) -> Iterator[Stack]:
    """The stack of the committed ``docker/compose.yaml``, up and ready."""
    variables = {"IMAGE": images.svdag, "REDIS_IMAGE": images.redis}
    s = Stack(docker, images.tree / "docker" / "compose.yaml", variables, keys[0])
    s.down(volumes=True)  # what an interrupted run left
    start = time.monotonic()
    try:
        FIGURES["up to ready, first (s)"] = f"{s.up():.1f}"
        yield s
    finally:
        FIGURES["stack tests (s)"] = f"{time.monotonic() - start:.0f}"
        s.down(volumes=True)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if FIGURES:
        terminalreporter.section("docker figures")
        for name, value in FIGURES.items():
            terminalreporter.write_line(f"{name}: {value}")
