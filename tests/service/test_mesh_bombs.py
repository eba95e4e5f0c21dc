"""Mesh bombs at upload: small files that declare or need huge amounts of memory get a
413/422 problem+json answer from a checker process, the API process stays small, a
killed checker is replaced, and good meshes still build afterwards."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.live_service import Service

from .conftest import children_of, mesh_bytes
from .test_bad_input import TRIANGLE_OBJ, assert_problem

POSITIONS = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
URI = "data:application/octet-stream;base64," + base64.b64encode(POSITIONS).decode()


def _gltf(**parts: Any) -> bytes:
    doc: dict[str, Any] = {
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "buffers": [{"uri": URI, "byteLength": 36}],
    }
    doc.update(parts)
    return json.dumps(doc).encode()


def _glb(doc: dict[str, Any], binary: bytes) -> bytes:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    length = 12 + 8 + len(text) + 8 + len(binary)
    return (
        struct.pack("<4sII", b"glTF", 2, length)
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + struct.pack("<II", len(binary), 0x004E4942)
        + binary
    )


def _zero_filled(count: int) -> bytes:
    """A glTF of ~300 bytes whose POSITION accessor has no data: the reader fills
    ``count`` zero vertices. Under the triangle cap at 10^8, but its parse needs more than
    the checker's 2 GiB (what the API process itself allocated before: 765 MB)."""
    accessor = {"componentType": 5126, "count": count, "type": "VEC3"}
    return _gltf(accessors=[accessor])


_DOUBLING = [{"children": [i + 1, i + 1]} for i in range(40)] + [{"mesh": 0}]
_PLY_HEAD = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
_PLY_HEAD += b"property float y\nproperty float z\n"

CORPUS: list[tuple[str, bytes, int, list[str]]] = [
    ("count.gltf", _gltf(accessors=[{"bufferView": 0, "componentType": 5126,
     "count": 10**9, "type": "VEC3"}]), 422, ["accessor 0 declares 1000000000 elements",
     "holds 36 bytes"]),
    ("zeros.gltf", _zero_filled(10**9), 413, ["accessor 0", "1000000000"]),
    ("zeros-within-cap.gltf", _zero_filled(10**8), 413, ["memory"]),
    ("views.gltf", _gltf(bufferViews=[{"buffer": 0, "byteLength": 36}] * 2000), 413,
     ["buffer views declare 72000 bytes"]),
    ("huge-buffer.glb", _glb(json.loads(_gltf(buffers=[{"byteLength": 2**40}])), POSITIONS),
     422, ["buffer 0 declares 1099511627776 bytes"]),
    ("instanced.gltf", _gltf(nodes=_DOUBLING), 413, ["node graph", "triangles"]),
    ("cycle.gltf", _gltf(nodes=[{"mesh": 0, "children": [1]}, {"children": [0]}]), 422,
     ["cycle"]),
    ("deep.gltf", b'{"asset": ' + b"[" * 200_000 + b"]" * 200_000 + b"}", 422,
     ["nested too deeply"]),
    ("faces.ply", _PLY_HEAD + b"element face 1000000000000\nproperty list uchar int "
     b"vertex_indices\nend_header\n" + POSITIONS, 413, ["1000000000000 faces"]),
    ("short.ply", _PLY_HEAD.replace(b"vertex 3", b"vertex 100000000") + b"end_header\n"
     + POSITIONS, 422, ["100000000 'vertex'", "36 bytes follow"]),
    ("vertices.off", b"OFF\n1000000000000 1 0\n0 0 0\n", 413, ["1000000000000 vertices"]),
    ("count.stl", b"\0" * 80 + struct.pack("<I", 10**9) + b"\0" * 50, 422,
     ["1000000000 triangles", "134 bytes"]),
    ("point.obj", b"v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", 422, ["zero extent"]),
    ("far.obj", b"v 1e17 0 0\nv 1e17 32 0\nv 1e17 0 32\nf 1 2 3\n", 422,
     ["too small for its distance"]),
    ("inf.obj", b"v 1e999 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", 422, ["non-finite"]),
]  # fmt: skip


def checkers(svc: Service) -> set[int]:
    """The API's checker processes."""
    assert svc.api is not None
    found = set()
    for pid in children_of(svc.api.pid):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except FileNotFoundError:
            continue
        if b"svdag_service.builder.mesh_check" in cmdline:
            found.add(pid)
    return found


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


@pytest.fixture(scope="module")
def bombed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """An API whose uploads up to 4 MiB are parsed at upload."""
    svc = Service(
        tmp_path_factory.mktemp("bombs") / "data", {"SVDAG_CHECK_UPLOAD_MAX_BYTES": str(4 << 20)}
    )
    try:
        svc.start_api()
        yield svc
    finally:
        svc.close()


def test_corpus_is_refused_and_the_api_stays_small(bombed: Service) -> None:
    assert bombed.api is not None
    assert bombed.upload(TRIANGLE_OBJ, "warm.obj", depth=4).status_code == 202
    before = rss_bytes(bombed.api.pid)
    outcomes = []
    for name, content, status, words in CORPUS:
        started = time.monotonic()
        body = assert_problem(bombed.upload(content, name, depth=5), status, *words)
        outcomes.append((name, len(content), status, time.monotonic() - started, body["detail"]))
    grown = rss_bytes(bombed.api.pid) - before
    for outcome in outcomes:
        name, size, status, seconds, detail = outcome
        print(f"{name:22} {size:7d} bytes -> {status} in {seconds:.2f} s: {detail}")
    print(f"API RSS grew by {grown / 2**20:.1f} MiB over the corpus")
    assert grown < 100 * 2**20


def test_latin1_obj_is_accepted(bombed: Service) -> None:
    mesh = b"# caf\xe9 cr\xe8me br\xfbl\xe9e\n" + TRIANGLE_OBJ
    assert bombed.upload(mesh, "latin1.obj", depth=4).status_code == 202


def test_memory_limit_kills_and_replaces_the_checker(bombed: Service) -> None:
    assert bombed.upload(TRIANGLE_OBJ, "t.obj", depth=4).status_code in (200, 202)
    old = checkers(bombed)
    assert old
    r = bombed.upload(_zero_filled(10**8), "zeros.gltf", depth=5)
    assert_problem(r, 413, "needs too much memory")
    assert bombed.upload(TRIANGLE_OBJ, "again.obj", depth=4).status_code in (200, 202)
    now = checkers(bombed)
    assert now
    assert len(now) <= 2
    assert now != old


def test_concurrent_bombs_and_good_meshes(bombed: Service) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def send(i: int) -> int:
        content = _zero_filled(10**8) if i % 2 else TRIANGLE_OBJ + f"# {i}\n".encode()
        return bombed.upload(content, "m.gltf" if i % 2 else "m.obj", depth=4).status_code

    with ThreadPoolExecutor(4) as pool:
        codes = list(pool.map(send, range(6)))
    assert codes == [202, 413] * 3
    assert len(checkers(bombed)) <= 2


def test_time_limit_kills_the_checker(tmp_path: Path) -> None:
    """A checker that has not answered within the time limit is killed and replaced, the
    upload answered 413 naming the limit. The checker is stopped (SIGSTOP) rather than
    given a slow mesh, so that no machine is fast enough to answer in time."""
    svc = Service(
        tmp_path / "data",
        {"SVDAG_CHECK_UPLOAD_MAX_BYTES": str(4 << 20), "SVDAG_CHECK_UPLOAD_SECONDS": "2"},
    )
    stuck: set[int] = set()
    try:
        svc.start_api()
        assert svc.upload(TRIANGLE_OBJ, "t.obj", depth=4).status_code == 202  # starts one
        stuck = checkers(svc)
        assert stuck
        for pid in stuck:
            os.kill(pid, signal.SIGSTOP)
        r = svc.upload(mesh_bytes("stanford_bunny.obj"), "bunny.obj", depth=5)
        assert_problem(r, 413, "longer than 2 s")
        assert not (stuck & checkers(svc))  # killed, not left stopped
        again = svc.upload(TRIANGLE_OBJ + b"# again\n", "t.obj", depth=4)
        assert again.status_code == 202, again.text
    finally:
        for pid in stuck:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        svc.close()


def test_a_good_mesh_still_builds(bombed: Service) -> None:
    bombed.start_worker()
    r = bombed.upload(mesh_bytes("teapot.obj"), "teapot.obj", depth=5)
    assert r.status_code in (200, 202), r.text
    assert bombed.wait_job(r.json()["id"])["status"] == "done"
