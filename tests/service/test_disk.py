"""A full or read-only data directory, on a real small file system: a tmpfs mounted over
the data directory in a private mount namespace of the service's own (``unshare -m``),
seen from here through ``/proc/PID/root``. The answers are 507 or 503 problem+json with
no server path, nothing is left behind, and the service goes on; and the scratch
sweep at start-up.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.live_service import MESHES, Service

PROBLEM = "application/problem+json"
TRIANGLE_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
MOUNT = 'mount -t tmpfs -o size={size} tmpfs "$SVDAG_DATA" && exec "$0" "$@"'


def _unshare_works() -> str | None:
    """Why a private mount namespace with a tmpfs cannot be made here, or ``None``."""
    if shutil.which("unshare") is None or shutil.which("nsenter") is None:
        return "unshare or nsenter is not installed"
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c",
         "mount -t tmpfs -o size=1m tmpfs /mnt"],
        capture_output=True,
        text=True,
    )  # fmt: skip
    if probe.returncode != 0:
        return f"unshare -m / mount -t tmpfs is not allowed here: {probe.stderr.strip()}"
    return None


needs_namespace = pytest.mark.skipif(_unshare_works() is not None, reason=str(_unshare_works()))


class SmallDisk(Service):
    """A service whose data directory is a tmpfs of ``size`` in a mount namespace of its own."""

    def __init__(self, data: Path, size: str, env: dict[str, str] | None = None) -> None:
        data.mkdir(parents=True)
        program = ["unshare", "-m", "--propagation", "private", "sh", "-c",
                   MOUNT.format(size=size), sys.executable, "-m", "svdag.cli"]  # fmt: skip
        super().__init__(data, env, program=program)

    @property
    def inside(self) -> Path:
        """The data directory as the service sees it (the tmpfs)."""
        assert self.api is not None
        return Path(f"/proc/{self.api.pid}/root") / str(self.data).lstrip("/")

    def free(self) -> int:
        st = os.statvfs(self.inside)
        return st.f_bavail * st.f_frsize

    def entries(self, sub: str) -> list[str]:
        return sorted(p.name for p in (self.inside / sub).iterdir())

    def nsenter(self, *command: str) -> None:
        assert self.api is not None
        subprocess.run(["nsenter", "-t", str(self.api.pid), "-m", *command], check=True)


@pytest.fixture
def small_disk(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[SmallDisk]:
    """An API alone on an 8 MiB tmpfs; ``SVDAG_MIN_FREE_BYTES`` is the test's parameter
    (``indirect``), 0 by default."""
    min_free = str(getattr(request, "param", 0))
    svc = SmallDisk(tmp_path / "data", "8m", {"SVDAG_MIN_FREE_BYTES": min_free})
    try:
        svc.start_api()
        assert svc.inside.is_dir()
        assert svc.free() <= 8 * 2**20
        yield svc
    finally:
        svc.close()


def assert_pathless_problem(r: httpx.Response, status: int, svc: Service) -> str:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    assert body["status"] == status
    for secret in (str(svc.data), "/proc", "/tmp", str(svc.data.parent)):
        assert secret not in r.text, r.text
    return str(body["detail"])


@needs_namespace
def test_upload_larger_than_the_disk_is_507(small_disk: SmallDisk) -> None:
    big = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * (12 * 2**20 // 32)  # 12 MiB, 8 MiB disk
    r = small_disk.upload(big, "big.obj", depth=4)
    detail = assert_pathless_problem(r, 507, small_disk)
    assert "disk space" in detail
    assert small_disk.entries("tmp") == []
    assert small_disk.entries("uploads") == []
    assert small_disk.http.get("/healthz").status_code == 200
    ok = small_disk.upload(TRIANGLE_OBJ, "t.obj", depth=4)
    assert ok.status_code == 202, ok.text
    assert small_disk.entries("uploads") == [ok.json()["id"]]


@needs_namespace
@pytest.mark.parametrize("small_disk", [100 * 2**20], indirect=True)
def test_below_min_free_bytes_build_is_507_and_not_ready(small_disk: SmallDisk) -> None:
    started = time.monotonic()
    r = small_disk.upload(TRIANGLE_OBJ, "t.obj", depth=4)
    assert time.monotonic() - started < 5
    assert "SVDAG_MIN_FREE_BYTES" in assert_pathless_problem(r, 507, small_disk)
    assert r.headers.get("retry-after")
    ready = small_disk.http.get("/readyz")
    detail = assert_pathless_problem(ready, 503, small_disk)
    assert "nearly full" in detail, detail
    assert "free" in detail, detail
    assert small_disk.entries("tmp") == []
    assert small_disk.entries("uploads") == []


def _read_only(svc: SmallDisk) -> None:
    """A read-only bind over the tmpfs (a remount is busy with the open databases): paths
    opened from now on are read-only, as after an operator's remount."""
    svc.nsenter("mount", "--bind", str(svc.data), str(svc.data))
    svc.nsenter("mount", "-o", "remount,bind,ro", str(svc.data))


@needs_namespace
def test_read_only_data_directory_is_503(small_disk: SmallDisk) -> None:
    _read_only(small_disk)
    r = small_disk.upload(TRIANGLE_OBJ, "t.obj", depth=4)
    assert "cannot write" in assert_pathless_problem(r, 503, small_disk)
    ready = small_disk.http.get("/readyz")
    assert "not writable" in assert_pathless_problem(ready, 503, small_disk)
    assert small_disk.http.get("/healthz").status_code == 200


@needs_namespace
def test_builds_again_once_writable(small_disk: SmallDisk) -> None:
    _read_only(small_disk)
    assert small_disk.http.get("/readyz").status_code == 503
    small_disk.nsenter("umount", "-l", str(small_disk.data))
    for i in range(3):
        r = small_disk.upload(TRIANGLE_OBJ + f"# {i}\n".encode(), "t.obj", depth=4)
        assert r.status_code == 202, r.text


@needs_namespace
def test_worker_that_cannot_store_its_dag_fails_the_job(tmp_path: Path) -> None:
    """API and worker as one ``svdag serve --workers 1`` on a 16 MiB tmpfs, filled so that
    the upload fits and the DAG (about 1 MB: bunny at depth 10) does not."""
    mesh = (MESHES / "stanford_bunny.obj").read_bytes()
    svc = SmallDisk(tmp_path / "data", "16m", {"SVDAG_MIN_FREE_BYTES": "0"})
    try:
        svc.start_api(workers=1)
        filler = svc.inside / "filler"
        headroom = 384 * 1024  # for the job state's writes; less than the DAG
        with open(filler, "wb") as f:
            f.truncate(0)
            f.write(b"\0" * (svc.free() - len(mesh) - headroom))
        r = svc.upload(mesh, "bunny.obj", depth=10)
        assert r.status_code == 202, r.text
        job = svc.wait_job(r.json()["id"], timeout=300)
        assert job["status"] == "failed", job
        error = str(job["error"])
        assert "disk space" in error
        assert str(svc.data) not in error
        assert "/tmp" not in error
        assert svc.entries("tmp") == []
        assert svc.entries("uploads") == []
        assert svc.entries("dags") == [] or all(
            not any((svc.inside / "dags" / d).iterdir()) for d in svc.entries("dags")
        )
        filler.unlink()
        assert svc.http.get("/healthz").status_code == 200
    finally:
        svc.close()


def test_stale_scratch_is_swept_at_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    (data / "tmp").mkdir(parents=True)
    old, fresh = data / "tmp" / "upload-old", data / "tmp" / "upload-fresh"
    old_dir = data / "tmp" / "entry-old"
    old.write_bytes(b"left by a crash")
    fresh.write_bytes(b"a live upload")
    old_dir.mkdir()
    (old_dir / "dag.svdag").write_bytes(b"x")
    two_hours_ago = time.time() - 7200
    for path in (old_dir / "dag.svdag", old_dir, old):
        os.utime(path, (two_hours_ago, two_hours_ago))
    svc = Service(data)
    try:
        svc.start_api()
        assert sorted(p.name for p in (data / "tmp").iterdir()) == ["upload-fresh"]
    finally:
        svc.close()
