"""Hostile input against a real ``svdag serve`` process: every answer is a short
``application/problem+json`` (or the documented success), the input is not echoed back,
the API stays alive and its memory stays flat; then slow and stalled connections are
dropped on time without leaving descriptors or scratch files behind.
"""

from __future__ import annotations

import base64
import io
import json
import os
import select
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

import svdag
from tests.live_service import MESHES, Service

PROBLEM = "application/problem+json"
ECHO_LIMIT = 100
"""Most characters of a client's input an answer may repeat."""
TRIANGLE_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
RSS_GROWTH_LIMIT = 100 * 2**20


def rss_bytes(pid: int) -> int:
    """Resident memory of process ``pid`` (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for {pid}")


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def api_pid(svc: Service) -> int:
    assert svc.api is not None
    return svc.api.pid


def assert_problem(
    r: httpx.Response, *statuses: int, sent: str | bytes = "", words: tuple[str, ...] = ()
) -> dict[str, Any]:
    """``r`` is a problem+json of one of ``statuses`` whose detail has ``words`` and that
    repeats at most ECHO_LIMIT characters of ``sent``."""
    assert r.status_code in statuses, (r.status_code, r.text[:500])
    assert r.headers["content-type"] == PROBLEM, r.headers
    body: dict[str, Any] = r.json()
    assert body["status"] == r.status_code
    assert body["title"]
    assert body["detail"]
    assert len(r.content) < 1000, r.text[:500]
    for word in words:
        assert word in body["detail"], (word, body["detail"])
    text = sent.decode("utf-8", "replace") if isinstance(sent, bytes) else sent
    if len(text) > ECHO_LIMIT:
        window = text[: ECHO_LIMIT + 1]
        assert window not in r.text, r.text[:500]
        assert repr(window)[1:-1] not in r.text, r.text[:500]
    return body


def exchange(port: int, data: bytes, wait: float = 10.0) -> bytes:
    """Send ``data`` on a fresh connection and read until the server closes (or ``wait``)."""
    out = b""
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.settimeout(wait)
        try:
            sock.sendall(data)
            while chunk := sock.recv(65536):
                out += chunk
        except (TimeoutError, ConnectionResetError, BrokenPipeError):
            pass
    return out


def raw_problem(answer: bytes, *statuses: int) -> dict[str, Any]:
    """The problem+json of a raw HTTP answer with one of ``statuses``."""
    head, _, body = answer.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    assert status in statuses, answer[:300]
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    assert headers["content-type"] == PROBLEM, headers
    problem: dict[str, Any] = json.loads(body)
    assert problem["status"] == status
    assert len(body) < 1000
    return problem


# ----------------------------------------------------------------------------- the service


@dataclass
class Hostile:
    """The corpus's service, the id of a built DAG, its file and the API's starting RSS."""

    svc: Service
    dag_id: str
    dag_file: Path
    rss_start: int

    @property
    def port(self) -> int:
        return self.svc.port

    def dag(self) -> svdag.DAG:
        return svdag.DAG.load(self.dag_file)

    def center(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        """Mesh coordinates of the grid's center."""
        grid = self.svc.http.get(f"/dag/{self.dag_id}/stats").json()["stats"]["grid"]
        origin = np.asarray(grid["origin"], dtype=np.float64)
        return origin + 32 * float(grid["voxel_size"])  # depth 6: 64 voxels


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hostile]:
    """An API alone (its worker stops after building suzanne at depth 6)."""
    root = tmp_path_factory.mktemp("hostile")
    svc = Service(root / "data", {"SVDAG_CHECK_UPLOAD_MAX_BYTES": "65536"})
    try:
        svc.start_api()
        svc.start_worker()
        r = svc.upload((MESHES / "suzanne.obj").read_bytes(), "suzanne.obj", depth=6)
        dag_id = r.json()["id"]
        assert svc.wait_job(dag_id)["status"] == "done"
        svc.stop_workers()
        dag_file = root / "suzanne.svdag"
        dag_file.write_bytes(svc.http.get(f"/dag/{dag_id}").content)
        warm = {"origins": [[0, 0, 0]], "directions": [[0, 0, 1]]}
        assert svc.http.post(f"/dag/{dag_id}/rays", json=warm).status_code == 200
        assert svc.upload(TRIANGLE_OBJ, "t.obj", depth=4).status_code == 202
        yield Hostile(svc, dag_id, dag_file, rss_bytes(api_pid(svc)))
    finally:
        svc.close()


# ----------------------------------------------------------------------------- rays


def _nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


RAY_BODIES: dict[str, bytes] = {
    "nested 100000 deep": b'{"origins": ' + _nested(100_000) + b', "directions": [[0, 0, 1]]}',
    "object nested 50000 deep": b'{"a": ' * 50_000 + b"1" + b"}" * 50_000,
    "400-digit integer": b'{"origins": [[' + b"9" * 400 + b', 0, 0]], "directions": [[0, 0, 1]]}',
    "400-digit negative": b'{"origins": [[-' + b"9" * 400 + b', 0, 0]], "directions": [[0, 0, 1]]}',
    "exponent 1e999": b'{"origins": [[1e999, 0, 0]], "directions": [[0, 0, 1]]}',
    "NaN literal": b'{"origins": [[NaN, 0, 0]], "directions": [[0, 0, 1]]}',
    "list in a coordinate": b'{"origins": [[[0], 0, 0]], "directions": [[0, 0, 1]]}',
    "boolean coordinate": b'{"origins": [[true, 0, 0]], "directions": [[0, 0, 1]]}',
    "string coordinate": b'{"origins": [["0", 0, 0]], "directions": [[0, 0, 1]]}',
    "not an object": b"[1, 2, 3]",
    "invalid UTF-8": b'{"origins": "\xff\xfe"}',
    "10 kB key": b'{"' + b"k" * 10_000 + b'": 1}',
}


@pytest.mark.parametrize("label", list(RAY_BODIES))
def test_json_rays_corpus_is_422(hostile: Hostile, label: str) -> None:
    body = RAY_BODIES[label]
    r = hostile.svc.http.post(
        f"/dag/{hostile.dag_id}/rays", content=body, headers={"Content-Type": "application/json"}
    )
    assert_problem(r, 422, sent=body)


def _rays_answer(hostile: Hostile, origins: Any, directions: Any) -> httpx.Response:
    doc = {"origins": np.asarray(origins).tolist(), "directions": np.asarray(directions).tolist()}
    return hostile.svc.http.post(f"/dag/{hostile.dag_id}/rays", json=doc)


def wrong_hits(answer: dict[str, Any], origins: Any, directions: Any, dag: svdag.DAG) -> int:
    """Rays the API says hit a voxel that float64 tracing (``DAG.raycast``) does not hit."""
    ref_t, ref_voxel = dag.raycast(np.asarray(origins), np.asarray(directions))
    wrong = 0
    for voxel, t, ref in zip(answer["voxel"], ref_t, ref_voxel, strict=True):
        if voxel is not None and (not np.isfinite(t) or list(ref) != voxel):
            wrong += 1
    return wrong


# (origin offset from the grid's center or absolute, direction), mesh units.
OVERFLOW_RAYS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], bool]] = {
    "origin z 1e38": ((0, 0, 1e38), (0, 0, -1), True),
    "origin z 3e38, direction -3e38": ((0, 0, 3e38), (0, 0, -3e38), True),
    "origin 3e38 on every axis": ((3e38, 3e38, 3e38), (-1, -1, -1), False),
    "origin x -3e38": ((-3e38, 0, 0), (1, 0, 0), True),
    "direction 1e38": ((0, 0, 100), (0, 0, -1e38), True),
    "direction 1e-38": ((0, 0, 100), (0, 0, -1e-38), True),
    "direction 1e-45 (subnormal)": ((0, 0, 100), (0, 0, -1e-45), True),
    "tiny side components": ((0, 0, 100), (1e-38, 1e-38, -1), True),
}


@pytest.mark.parametrize("label", list(OVERFLOW_RAYS))
def test_rays_beyond_float32_are_refused_or_right(hostile: Hostile, label: str) -> None:
    """422, or an answer with no hit that float64 tracing does not find (a miss where the
    hit's t is beyond float32 is the tracer's to answer)."""
    offset, direction, from_center = OVERFLOW_RAYS[label]
    origin = hostile.center() + offset if from_center else np.asarray(offset)
    r = _rays_answer(hostile, [origin], [direction])
    if r.status_code == 422:
        assert_problem(r, 422)
        return
    assert r.status_code == 200, r.text
    assert wrong_hits(r.json(), [origin], [direction], hostile.dag()) == 0, r.text


def test_npy_rays_beyond_float32_are_422(hostile: Hostile) -> None:
    rays = np.zeros((2, 6), dtype=np.float32)
    rays[:, 5] = -1
    rays[1, 2] = 3e38  # finite in float32, infinite in voxels
    buf = io.BytesIO()
    np.save(buf, rays)
    r = hostile.svc.http.post(
        f"/dag/{hostile.dag_id}/rays",
        content=buf.getvalue(),
        headers={"Content-Type": "application/x-npy"},
    )
    assert assert_problem(r, 422, words=("origins",))["ray"] == 1


def _random_rays(
    hostile: Hostile, seed: int, spread: float, distance: float, scale: float
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """100 rays aimed near the grid's center from ``distance`` away, direction length ``scale``."""
    rng = np.random.default_rng(seed)
    target = hostile.center() + rng.uniform(-spread, spread, (100, 3))
    unit = rng.normal(size=(100, 3))
    unit /= np.linalg.norm(unit, axis=1)[:, None]
    return target + distance * unit, -unit * scale


@pytest.mark.parametrize(
    ("seed", "distance", "scale"),
    [
        pytest.param(2, 0.0, 1e-38, id="directions 1e-38 inside the grid"),
        pytest.param(2, 0.0, 1e-25, id="directions 1e-25 inside the grid"),
        pytest.param(1, 1e6, 1.0, id="origins 1e6 mesh units away"),
    ],
)
def test_tiny_or_far_rays_hit_no_wrong_voxel(
    hostile: Hostile, seed: int, distance: float, scale: float
) -> None:
    origins, directions = _random_rays(hostile, seed, 1.5 if distance == 0 else 0.8,
                                       distance, scale)  # fmt: skip
    r = _rays_answer(hostile, origins, directions)
    assert r.status_code == 200, r.text
    assert wrong_hits(r.json(), origins, directions, hostile.dag()) == 0


# ----------------------------------------------------------------------------- GET /dags


CURSORS = {
    "nested JSON": _nested(5000).decode(),
    "base64 of nested JSON": base64.urlsafe_b64encode(_nested(3000)).decode(),
    "huge integer": "9" * 5000,
    "base64 garbage": "!!!!@@@@====",
    "base64 of an object": base64.urlsafe_b64encode(b'{"x": 1}').decode(),
    "10 kB string": "A" * 10_000,
    "NUL": "\x00",
}


@pytest.mark.parametrize("label", list(CURSORS))
def test_bad_cursors_are_422(hostile: Hostile, label: str) -> None:
    cursor = CURSORS[label]
    assert_problem(hostile.svc.http.get("/dags", params={"cursor": cursor}), 422, sent=cursor)


@pytest.mark.parametrize("limit", ["1_0", "+5", " 10", "10 ", "10.0", "١٠", "0x10", "-1", "9" * 30])
def test_loose_limits_are_422(hostile: Hostile, limit: str) -> None:
    assert_problem(hostile.svc.http.get("/dags", params={"limit": limit}), 422)


@pytest.mark.parametrize(
    "params", [{"width": "1_0"}, {"height": "+64"}, {"ao": "0.0"}, {"azimuth": "1_0"}]
)
def test_loose_render_parameters_are_422(hostile: Hostile, params: dict[str, str]) -> None:
    r = hostile.svc.http.get(f"/dag/{hostile.dag_id}/render.png", params=params)
    assert_problem(r, 422)


# ----------------------------------------------------------------------------- POST /build


BAD_FIELDS: dict[str, dict[str, str]] = {
    "depth 1_7": {"depth": "1_7"},
    "depth +5": {"depth": "+5"},
    "depth Arabic-Indic": {"depth": "١٧"},
    "depth 17.0": {"depth": "17.0"},
    "depth of 5000 digits": {"depth": "9" * 5000},
    "depth -5": {"depth": "-5"},
    "bounds nan": {"bounds": "nan,0,0,1", "depth": "4"},
    "bounds inf": {"bounds": "0,0,0,inf", "depth": "4"},
    "bounds -infinity": {"bounds": "-infinity,0,0,1", "depth": "4"},
    "bounds 1_0": {"bounds": "1_0,0,0,1", "depth": "4"},
    "bounds hex": {"bounds": "0x1,0,0,1", "depth": "4"},
    "bounds 1e400": {"bounds": "0,0,0,1e400", "depth": "4"},
    "bounds Arabic-Indic": {"bounds": "١,0,0,1", "depth": "4"},
    "bounds of 5000 characters": {"bounds": "1," * 2500, "depth": "4"},
    "1 MB depth": {"depth": "4" * 1_000_000},
    "1 MB unknown field": {"x" * 1000: "4" * 1_000_000},
}


@pytest.mark.parametrize("label", list(BAD_FIELDS))
def test_bad_build_fields_are_422(hostile: Hostile, label: str) -> None:
    fields = BAD_FIELDS[label]
    r = hostile.svc.upload(TRIANGLE_OBJ, "t.obj", **fields)
    assert_problem(r, 422, sent="".join(fields) + "".join(fields.values()))


def test_5000_unknown_fields_are_422_at_once(hostile: Hostile) -> None:
    fields = {f"field{i}": "x" for i in range(5000)}
    started = time.monotonic()
    r = hostile.svc.upload(TRIANGLE_OBJ, "t.obj", **fields)
    took = time.monotonic() - started
    body = assert_problem(r, 422)
    assert len(body["detail"]) < 300
    assert "field4999" not in r.text
    assert took < 10, took


def test_mesh_part_twice_is_422(hostile: Hostile) -> None:
    files = [("mesh", ("a.obj", TRIANGLE_OBJ)), ("mesh", ("b.obj", TRIANGLE_OBJ))]
    r = hostile.svc.http.post("/build", files=files, data={"depth": "4"})
    assert_problem(r, 422, words=("more than one",))


FILENAMES = [
    "../../etc/passwd.obj",
    "/tmp/absolute.obj",
    "..\\..\\windows.obj",
    "a\x00b.obj",
    "\x00",
    "x" * 10_000 + ".obj",
    "\u202eobj.exe",
    "ok/../../../escape.obj",
]


@pytest.mark.parametrize("filename", FILENAMES, ids=range(len(FILENAMES)))
def test_filename_tricks_write_nothing_outside_data(hostile: Hostile, filename: str) -> None:
    root = hostile.svc.data.parent
    before = {p for p in root.rglob("*") if not p.is_relative_to(hostile.svc.data)}
    r = hostile.svc.upload(TRIANGLE_OBJ + filename.encode(errors="replace")[:40], filename, depth=4)
    if r.status_code in (200, 202):
        job = r.json()
        assert job["filename"] is None or "/" not in job["filename"]
    else:
        assert_problem(r, 400, 422, sent=filename)
    after = {p for p in root.rglob("*") if not p.is_relative_to(hostile.svc.data)}
    assert {p for p in after - before if "-logs" not in str(p)} == set()
    assert not Path("/etc/passwd.obj").exists()
    assert not Path("/tmp/absolute.obj").exists()
    assert not (root.parent / "escape.obj").exists()


def _multipart(content_length: bytes) -> bytes:
    body = (
        b'--b\r\nContent-Disposition: form-data; name="mesh"; filename="t.obj"\r\n\r\n'
        + TRIANGLE_OBJ
        + b"\r\n--b--\r\n"
    )
    return (
        b"POST /build HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        b"Content-Length: " + content_length + b"\r\n\r\n" + body
    )


@pytest.mark.parametrize(
    ("length", "statuses"),
    [
        ("²".encode(), (400,)),
        (b"1e3", (400,)),
        (b"1" + b"0" * 30, (400, 413)),
        (b"1" + b"0" * 18, (413,)),
        (b"-1", (400,)),
        (b"+111", (400,)),
        (b"111, 111", (400,)),
        (b"0x6f", (400,)),
    ],
)
def test_bad_content_lengths(hostile: Hostile, length: bytes, statuses: tuple[int, ...]) -> None:
    raw_problem(exchange(hostile.port, _multipart(length)), *statuses)


# ----------------------------------------------------------------------------- Range


@pytest.mark.parametrize(
    ("header", "statuses"),
    [
        ("bytes=0-1_0", (200,)),
        ("bytes=-0", (416,)),
        ("bytes= 0-1", (200, 206)),
        ("bytes=٠-١", (200,)),
        ("bytes=1-0", (200, 416)),
        ("bytes=0-99999999999999999999999", (200, 206)),
        ("bytes=-99999999999999999999999", (200, 206)),
        ("bytes=0-1,3-4", (200, 206)),
        ("bytes=0-1, 3-4, 5-6", (200, 206)),
        ("bytes=" + ",".join(f"{i}-{i}" for i in range(2000)), (200, 206, 416)),
        ("bytes=99999999-", (416,)),
        ("bytes=" + "0" * 30 + "-1", (200, 206)),
        ("items=0-1", (200,)),
        ("bytes=--1", (200,)),
    ],
)
def test_hostile_ranges(hostile: Hostile, header: str, statuses: tuple[int, ...]) -> None:
    whole = hostile.dag_file.read_bytes()
    r = hostile.svc.http.get(f"/dag/{hostile.dag_id}", headers=[(b"range", header.encode())])
    assert r.status_code in statuses, (r.status_code, r.headers)
    if r.status_code == 200:
        assert r.content == whole
    elif r.status_code == 206:
        first, last = (
            int(x) for x in r.headers["content-range"].split()[1].split("/")[0].split("-")
        )
        assert r.content == whole[first : last + 1]
    else:
        assert_problem(r, 416, sent=header)
        assert r.headers["content-range"] == f"bytes */{len(whole)}"


# ----------------------------------------------------------------------------- ids


@pytest.mark.parametrize(
    "path",
    [
        "/jobs/" + "a" * 10_000,
        "/dag/" + "a" * 30 + "%00" + "b" * 31,
        "/dag/%C3%A9%E2%80%AE%F0%9F%98%80",
        "/dag/" + "c" * 10_000 + "/stats",
        "/dag/" + "d" * 10_000 + "/render.png",
        "/no/such/" + "e" * 10_000,
        "/dag/%2e%2e%2fjobs.sqlite3",
    ],
    ids=["job 10 kB", "dag NUL", "dag unicode", "stats 10 kB", "render 10 kB", "route 10 kB",
         "dag dot-dot"],
)  # fmt: skip
def test_hostile_ids_are_short_404s(hostile: Hostile, path: str) -> None:
    assert_problem(hostile.svc.http.get(path), 404, sent=path)


def test_hostile_id_for_rays_is_short_404(hostile: Hostile) -> None:
    path = "/dag/" + "f" * 10_000 + "/rays"
    r = hostile.svc.http.post(path, json={"origins": [[0, 0, 0]], "directions": [[0, 0, 1]]})
    assert_problem(r, 404, sent=path)


# ----------------------------------------------------------------------------- headers


def test_authorization_of_100_kb_is_431(hostile: Hostile) -> None:
    r = hostile.svc.http.get("/dags", headers={"Authorization": "Bearer " + "k" * 100_000})
    assert_problem(r, 431)


def test_headers_under_the_limit_are_served(hostile: Hostile) -> None:
    r = hostile.svc.http.get("/dags", headers={"Authorization": "Bearer " + "k" * 30_000})
    assert r.status_code == 200
    many = [(f"x-h{i}", "v") for i in range(1000)]
    assert hostile.svc.http.get("/healthz", headers=many).status_code == 200


def test_too_many_headers_are_431(hostile: Hostile) -> None:
    many = [(f"x-header-{i}", "value") for i in range(5000)]
    assert_problem(hostile.svc.http.get("/healthz", headers=many), 431)


def test_header_of_20_mb_is_dropped_at_once(hostile: Hostile) -> None:
    started = time.monotonic()
    answer = exchange(hostile.port, b"GET /healthz HTTP/1.1\r\nX-Big: " + b"a" * 20 * 2**20)
    assert time.monotonic() - started < 10
    if answer:
        raw_problem(answer, 431)


def test_api_alive_and_memory_flat_after_the_corpus(hostile: Hostile) -> None:
    assert hostile.svc.http.get("/healthz").status_code == 200
    assert hostile.svc.upload(TRIANGLE_OBJ, "t.obj", depth=5).status_code == 202
    grown = rss_bytes(api_pid(hostile.svc)) - hostile.rss_start
    print(f"API RSS grew {grown / 2**20:.1f} MiB over the corpus")
    assert grown < RSS_GROWTH_LIMIT, grown


# ----------------------------------------------------------------------------- timeouts


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """An API that drops bodies idle for 1 s or longer than 4 s, and headers after 1 s."""
    svc = Service(
        tmp_path_factory.mktemp("slow") / "data",
        {
            "SVDAG_BODY_IDLE_SECONDS": "1",
            "SVDAG_BODY_MAX_SECONDS": "4",
            "SVDAG_HEADER_TIMEOUT_SECONDS": "1",
        },
    )
    try:
        svc.start_api()
        yield svc
    finally:
        svc.close()


def _closed_within(sock: socket.socket, seconds: float, trickle: bytes = b"") -> bytes | None:
    """Send ``trickle`` a byte every 0.5 s until the server answers and closes: what it
    sent, or ``None`` if the connection is still open after ``seconds``."""
    deadline = time.monotonic() + seconds
    answer = b""
    sent = 0
    while time.monotonic() < deadline:
        readable, _, _ = select.select([sock], [], [], 0.5)
        if readable:
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                return answer
            if not chunk:
                return answer
            answer += chunk
        elif sent < len(trickle):
            try:
                sock.sendall(trickle[sent : sent + 1])
            except (BrokenPipeError, ConnectionResetError):
                return answer
            sent += 1
    return None


def test_silent_connection_is_closed(slow: Service) -> None:
    with socket.create_connection(("127.0.0.1", slow.port)) as sock:
        started = time.monotonic()
        assert _closed_within(sock, 10) == b""
        print(f"silent connection closed after {time.monotonic() - started:.2f} s")


def test_trickled_headers_are_closed(slow: Service) -> None:
    with socket.create_connection(("127.0.0.1", slow.port)) as sock:
        answer = _closed_within(sock, 10, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + b"X" * 100)
        assert answer == b""


def _upload_head(length: int) -> bytes:
    return (
        b"POST /build HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        + f"Content-Length: {length}\r\n\r\n".encode()
        + b'--b\r\nContent-Disposition: form-data; name="mesh"; filename="t.obj"\r\n\r\n'
    )


def _no_scratch(svc: Service, seconds: float = 5) -> list[str]:
    """What stays in data/tmp after ``seconds`` (empty as soon as it is)."""
    deadline = time.monotonic() + seconds
    while True:
        left = [p.name for p in (svc.data / "tmp").iterdir()]
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.1)


def test_stalled_upload_is_408_and_leaves_no_scratch(slow: Service) -> None:
    with socket.create_connection(("127.0.0.1", slow.port)) as sock:
        sock.sendall(_upload_head(100_000) + b"v 0 0 0\n" * 1000)
        answer = _closed_within(sock, 10)
    assert answer is not None, "the stalled upload was not dropped"
    if answer:
        assert b" 408 " in answer.split(b"\r\n")[0], answer[:200]
        raw_problem(answer, 408)
    assert _no_scratch(slow) == []


def test_trickled_body_is_dropped(slow: Service) -> None:
    with socket.create_connection(("127.0.0.1", slow.port)) as sock:
        sock.sendall(_upload_head(10_000))
        started = time.monotonic()
        answer = _closed_within(sock, 12, b"v 0 0 0\n" * 100)
        took = time.monotonic() - started
    assert answer is not None, "a body trickled for 12 s was not dropped"
    assert took >= 3, took  # dropped by SVDAG_BODY_MAX_SECONDS, not the idle limit
    if answer:
        raw_problem(answer, 408)
    assert _no_scratch(slow) == []


def test_idle_connections_give_their_descriptors_back(slow: Service) -> None:
    pid = api_pid(slow)
    start = open_fds(pid)
    socks = [socket.create_connection(("127.0.0.1", slow.port)) for _ in range(200)]
    try:
        time.sleep(0.5)
        peak = open_fds(pid)
        deadline = time.monotonic() + 60
        while open_fds(pid) > start + 5 and time.monotonic() < deadline:
            time.sleep(0.2)
        end = open_fds(pid)
    finally:
        for sock in socks:
            sock.close()
    print(f"API descriptors: {start} at start, {peak} with 200 idle connections, {end} after")
    assert peak >= start + 100  # the connections were accepted
    assert end <= start + 5


def test_disconnect_mid_upload_is_no_error(slow: Service) -> None:
    for _ in range(3):
        with socket.create_connection(("127.0.0.1", slow.port)) as sock:
            sock.sendall(_upload_head(500_000) + b"v 0 0 0\n" * 5000)
            time.sleep(0.2)
    time.sleep(1.5)
    assert slow.http.get("/healthz").status_code == 200
    assert _no_scratch(slow) == []
    assert slow.upload(TRIANGLE_OBJ, "t.obj", depth=4).status_code == 202
    logs = slow.logs()
    for sign in ("Traceback", "unhandled error", " 500"):
        assert sign not in logs, logs


def test_connections_over_the_limit_get_a_503_problem(tmp_path: Path) -> None:
    svc = Service(tmp_path / "data", {"SVDAG_MAX_CONNECTIONS": "3"})
    held: list[socket.socket] = []
    try:
        svc.start_api()
        port = svc.port
        held = [socket.create_connection(("127.0.0.1", port)) for _ in range(3)]
        time.sleep(0.5)  # the server has accepted them
        with httpx.Client(base_url=svc.url, timeout=30) as fresh:
            r = fresh.get("/healthz")
        assert r.status_code == 503
        assert r.headers["content-type"] == "application/problem+json"
        assert "SVDAG_MAX_CONNECTIONS" in r.json()["detail"]
        assert r.headers["retry-after"] == "1"
        for s in held:
            s.close()
        held = []
        time.sleep(0.5)
        assert svc.http.get("/healthz").status_code == 200  # served again once they left
    finally:
        for s in held:
            s.close()
        svc.close()
