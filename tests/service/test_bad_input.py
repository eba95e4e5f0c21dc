"""Bad input: each gets a clear problem+json answer and loses nothing else."""

from __future__ import annotations

import json
import os
import struct
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.live_service import Service

from .conftest import mesh_bytes

PROBLEM = "application/problem+json"
TRIANGLE_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def assert_problem(r: httpx.Response, status: int, *words: str) -> dict[str, object]:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == PROBLEM
    body: dict[str, object] = r.json()
    assert body["status"] == status
    assert body["title"]
    detail = str(body["detail"])
    for word in words:
        assert word in detail, (word, detail)
    return body


@pytest.fixture
def limited(tmp_path: Path) -> Iterator[Service]:
    """An API alone with a 64 KiB upload limit."""
    svc = Service(tmp_path / "data", {"SVDAG_MAX_UPLOAD_BYTES": "65536"})
    try:
        svc.start_api()
        yield svc
    finally:
        svc.close()


def test_upload_over_limit_is_413(limited: Service) -> None:
    big = b"v 0 0 0\n" * 20000  # 160 KB
    r = limited.upload(big, "big.obj")
    assert_problem(r, 413, "SVDAG_MAX_UPLOAD_BYTES")

    def stream() -> Iterator[bytes]:  # no Content-Length: the limit holds while streaming
        boundary = b"bnd"
        yield b'--bnd\r\nContent-Disposition: form-data; name="mesh"; filename="a.obj"\r\n\r\n'
        for _ in range(20):
            yield b"v 0 0 0\n" * 1000
        yield b"\r\n--" + boundary + b"--\r\n"

    r = limited.http.post(
        "/build",
        content=stream(),
        headers={"Content-Type": "multipart/form-data; boundary=bnd"},
    )
    assert_problem(r, 413, "limit")
    assert list((limited.data / "uploads").iterdir()) == []
    assert [p.name for p in (limited.data / "tmp").iterdir()] == []
    ok = limited.upload(TRIANGLE_OBJ, "t.obj", depth=4)  # the service goes on
    assert ok.status_code == 202


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        ({"depth": 1}, ["depth 1", "2..12"]),
        ({"depth": 13}, ["depth 13"]),
        ({"depth": "ten"}, ["integer"]),
        ({"bounds": "1,2,3"}, ["x,y,z,side"]),
        ({"bounds": "0,0,0,0"}, ["side must be positive"]),
        ({"bounds": "0,0,nan,1"}, ["finite"]),
        ({"bounds": "a,b,c,d"}, ["four numbers"]),
        ({"bounds": "1e17,0,0,1", "depth": 4}, ["too small", "float64"]),
        ({"colour": "red"}, ["unknown form fields"]),
        ({"colors": "maybe"}, ["colors must be true or false"]),
        ({"color_error": "4"}, ["color_error needs colors=true"]),
        ({"colors": "true", "color_error": "256"}, ["color_error must be an integer 0..255"]),
        ({"colors": "true", "color_error": "-1"}, ["color_error must be an integer"]),
    ],
)
def test_bad_options_are_422(service: Service, fields: dict[str, object], words: list[str]) -> None:
    assert_problem(service.upload(TRIANGLE_OBJ, "t.obj", **fields), 422, *words)


@pytest.mark.parametrize(
    ("content", "filename", "words"),
    [
        (b'<?xml version="1.0"?><COLLADA></COLLADA>', "scene.dae", ["unsupported", "dae"]),
        (b"<model/>", "part.3mf", ["unsupported"]),
        (b"<?xml version='1.0'?><x3d/>", "noext", ["cannot tell the mesh type"]),
        (b"", "empty.obj", ["empty"]),
        (b"v 0 0 0\nv 1 0 0\n", "points.obj", ["no triangles"]),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x00", "b.ply", []),
        (b"OFF\n3 1 0\n0 0 0\n1 0 0\n", "short.off", []),
        (b"solid x\nendsolid x\n", "empty.stl", []),
        (b"glTF\x02\x00\x00\x00\x0c\x00\x00\x00", "bad.glb", []),
        (b'{"asset": {"version": "2.0"}, "meshes": [}', "bad.gltf", []),
    ],
)
def test_bad_meshes_are_422_at_upload(
    service: Service, content: bytes, filename: str, words: list[str]
) -> None:
    assert_problem(service.upload(content, filename, depth=5), 422, *words)


def test_form_errors(service: Service) -> None:
    r = service.http.post("/build", data={"depth": "5"})
    assert r.status_code in (415, 422)
    assert r.headers["content-type"] == PROBLEM
    r = service.http.post("/build", files={"other": ("t.obj", TRIANGLE_OBJ)}, data={"depth": "5"})
    assert_problem(r, 422, "unknown form fields")
    r = service.http.post("/build", files={"mesh": ("t.obj", b"")})
    assert_problem(r, 422, "empty")
    r = service.http.post("/build", content=TRIANGLE_OBJ, headers={"Content-Type": "text/plain"})
    assert_problem(r, 415, "multipart/form-data")


def _fifo(tmp_path: Path) -> Path:
    """A named pipe: anything that opens it for reading blocks, so a test would hang."""
    path = tmp_path / "trap"
    os.mkfifo(path)
    return path


def _unblock(path: Path) -> None:
    """Open the fifo's write side so a reader stuck on it (a failure) is released."""

    def run() -> None:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            os.close(fd)
        except OSError:
            pass

    threading.Thread(target=run, daemon=True).start()


def test_obj_mtllib_is_never_opened(service: Service, tmp_path: Path) -> None:
    trap = _fifo(tmp_path)
    mesh = f"mtllib {trap}\nusemtl m\n".encode() + TRIANGLE_OBJ
    try:
        r = service.upload(mesh, "with-mtl.obj", depth=4)
        assert r.status_code in (200, 202, 422), r.text
        if r.status_code != 422:
            assert service.wait_job(r.json()["id"], timeout=30)["status"] in ("done", "failed")
    finally:
        _unblock(trap)


def test_gltf_external_uri_is_refused(service: Service, tmp_path: Path) -> None:
    trap = _fifo(tmp_path)
    positions = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
    gltf = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            }
        ],
        "bufferViews": [{"buffer": 0, "byteLength": len(positions)}],
        "buffers": [{"uri": str(trap), "byteLength": len(positions)}],
    }
    try:
        r = service.upload(json.dumps(gltf).encode(), "external.gltf", depth=4)
        assert_problem(r, 422, "another file")
    finally:
        _unblock(trap)


def test_good_upload_still_works_after_bad_ones(service: Service) -> None:
    r = service.upload(mesh_bytes("teapot.obj"), "teapot.obj", depth=5)
    assert r.status_code in (200, 202)
    assert service.wait_job(r.json()["id"])["status"] == "done"


def test_colour_options_change_the_content_address_only_when_used(service: Service) -> None:
    plain = service.upload(TRIANGLE_OBJ, "t.obj", depth=4).json()["id"]
    off = service.upload(TRIANGLE_OBJ, "t.obj", depth=4, colors="false").json()["id"]
    on = service.upload(TRIANGLE_OBJ, "t.obj", depth=4, colors="true").json()["id"]
    lossy = service.upload(TRIANGLE_OBJ, "t.obj", depth=4, colors="1", color_error="8").json()
    assert plain == off
    assert len({plain, on, lossy["id"]}) == 3
    assert lossy["options"]["colors"] is True
    assert lossy["options"]["color_error"] == 8
