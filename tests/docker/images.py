"""The images of the container tests: the bases, Redis and svdag itself.

The defaults (``python:3.11-slim-bookworm``, ``redis:7-bookworm``) are used where the
engine has them or can pull them. Where no image registry is in reach, the base is a
minimal Debian 12 made with ``debootstrap`` from Debian's own mirror (Python 3.11 is its
``python3``) and imported, tagged by a hash of its recipe so that it is made once; Redis
is that base with Debian's ``redis-server`` (``redis.Dockerfile``). svdag's image is built
from ``docker/Dockerfile`` on an export of the committed tree (``git archive``): what a
user builds from a checkout, whatever is being edited beside it. The host's CA bundle
reaches the build as the BuildKit secret ``ca`` alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from tests.paths import REPO

from .engine import Docker

PYTHON_BASE = "python:3.11-slim-bookworm"
REDIS_BASE = "redis:7-bookworm"
MIRROR = "http://deb.debian.org/debian"
RECIPE = {
    "suite": "bookworm",
    "variant": "minbase",
    "include": ["ca-certificates", "python3", "python3-venv"],
    "mirror": MIRROR,
    "changes": [
        "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "ENV LANG=C.UTF-8",
        'CMD ["python3"]',
    ],
}
"""The local base: a Debian 12 like the default's, with python3 and python3-venv."""

REDIS_DOCKERFILE = Path(__file__).with_name("redis.Dockerfile")
PROXY_VARIABLES = ("HTTP_PROXY", "HTTPS_PROXY", "NO_PROXY", "http_proxy", "https_proxy", "no_proxy")


def _available(docker: Docker, image: str) -> bool:
    """Whether the engine has ``image`` or can pull it."""
    if docker.run("image", "inspect", image, check=False, timeout=60).returncode == 0:
        return True
    return docker.run("pull", image, check=False, timeout=300).returncode == 0


def python_base(docker: Docker) -> str:
    """``python:3.11-slim-bookworm`` where it can be had, else the local Debian 12."""
    if _available(docker, PYTHON_BASE):
        return PYTHON_BASE
    key = hashlib.sha256(json.dumps(RECIPE, sort_keys=True).encode()).hexdigest()[:16]
    tag = f"svdag-e2e/debian12-python:{key}"
    if docker.run("image", "inspect", tag, check=False, timeout=60).returncode != 0:
        _debootstrap_import(docker, tag)
    return tag


def _debootstrap_import(docker: Docker, tag: str) -> None:
    root = Path(tempfile.mkdtemp(prefix="svdag-rootfs-", dir="/var/tmp"))
    try:
        include = ",".join(RECIPE["include"])
        argv = ["debootstrap", f"--variant={RECIPE['variant']}", f"--include={include}"]
        done = subprocess.run(
            [*argv, str(RECIPE["suite"]), str(root), MIRROR],
            capture_output=True,
            text=True,
            timeout=1800,
            check=False,
        )
        if done.returncode != 0:
            pytest.fail(f"debootstrap failed:\n{done.stdout[-3000:]}\n{done.stderr[-2000:]}")
        for cache in ("var/cache/apt/archives", "var/lib/apt/lists"):
            shutil.rmtree(root / cache, ignore_errors=True)
            (root / cache / "partial").mkdir(parents=True)
        _import(docker, root, tag)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _import(docker: Docker, root: Path, tag: str) -> None:
    changes = [arg for change in RECIPE["changes"] for arg in ("--change", change)]
    tar = subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE)
    done = subprocess.run(
        [docker.client, "import", *changes, "-", tag],
        stdin=tar.stdout,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    tar.wait(60)
    if done.returncode != 0 or tar.returncode != 0:
        pytest.fail(f"docker import of the debootstrapped base failed: {done.stderr[-2000:]}")


def redis_image(docker: Docker, base: str) -> str:
    """``redis:7-bookworm`` where it can be had, else Debian's redis-server on ``base``."""
    if _available(docker, REDIS_BASE):
        return REDIS_BASE
    tag = "svdag-e2e/redis:latest"
    with tempfile.TemporaryDirectory() as context:
        docker.run(
            "build",
            "--quiet",
            "--file",
            str(REDIS_DOCKERFILE),
            "--build-arg",
            f"BASE_IMAGE={base}",
            "--tag",
            tag,
            context,
            timeout=1800,
        )
    return tag


def export_head(dest: Path) -> str:
    """Extract the committed tree (``HEAD``) into ``dest``; returns the commit's hash."""
    commit = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.strip()
    archive = subprocess.Popen(
        ["git", "-C", str(REPO), "archive", "--format=tar", commit], stdout=subprocess.PIPE
    )
    subprocess.run(["tar", "-x", "-C", str(dest)], stdin=archive.stdout, check=True, timeout=300)
    if archive.wait(60) != 0:
        pytest.fail(f"git archive {commit} failed")
    return commit


def ca_bundle() -> Path | None:
    """The host's CA bundle (what its pip trusts), if it has one."""
    for name in ("PIP_CERT", "SSL_CERT_FILE", "REQUESTS_CA_BUNDLE"):
        value = os.environ.get(name)
        if value and Path(value).is_file():
            return Path(value)
    default = Path("/etc/ssl/certs/ca-certificates.crt")
    return default if default.is_file() else None


def build_svdag(docker: Docker, context: Path, base: str, tag: str) -> float:
    """``docker build`` of ``docker/Dockerfile`` in ``context`` as the README says, on
    ``base``, with the host's CA bundle as a secret and its proxy variables (Docker's
    predefined build arguments, kept out of the image's history); returns the seconds."""
    argv = ["build", "--file", "docker/Dockerfile", "--tag", tag]
    argv += ["--build-arg", f"BASE_IMAGE={base}"]
    bundle = ca_bundle()
    if bundle is not None:
        argv += ["--secret", f"id=ca,src={bundle}"]
    for name in PROXY_VARIABLES:
        if name in os.environ:
            argv += ["--build-arg", name]
    start = time.monotonic()
    docker.run(*argv, str(context), timeout=3000)
    return time.monotonic() - start
