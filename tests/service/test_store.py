"""The DAG store on real files: crc check on entry, atomic entries, LRU quota, pins."""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import pytest

from svdag import FormatError
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.storage.store import DagCache, DagStore
from tests.live_service import MESHES, Service

from .conftest import variant


@pytest.fixture(scope="module")
def dag_bytes() -> list[bytes]:
    """Three real, distinct .svdag files (suzanne at depths 4, 5, 6)."""
    return [build_mesh(MESHES / "suzanne.obj", BuildOptions(depth=d)).data for d in (4, 5, 6)]


def _id(n: int) -> str:
    return hashlib.sha256(str(n).encode()).hexdigest()


def test_put_checks_crc_and_leaves_nothing_behind(tmp_path: Path, dag_bytes: list[bytes]) -> None:
    store = DagStore(tmp_path / "dags", tmp_path / "tmp")
    bad = bytearray(dag_bytes[1])
    bad[-1] ^= 0xFF
    with pytest.raises(FormatError, match="crc"):
        store.put(_id(1), bytes(bad), {})
    assert store.get(_id(1)) is None
    assert list((tmp_path / "tmp").iterdir()) == []
    stored = store.put(_id(1), dag_bytes[1], {"stats": {"x": 1}})
    assert stored.path.read_bytes() == dag_bytes[1]
    assert stored.etag == '"' + hashlib.sha256(dag_bytes[1]).hexdigest() + '"'
    assert store.get(_id(1)) == stored
    again = store.put(_id(1), dag_bytes[1], {"stats": {"x": 1}})  # same content: no-op
    assert again.path == stored.path
    assert list((tmp_path / "tmp").iterdir()) == []


def test_quota_evicts_least_recently_used_but_not_pinned(
    tmp_path: Path, dag_bytes: list[bytes]
) -> None:
    sizes = [len(d) for d in dag_bytes]
    store = DagStore(tmp_path / "dags", tmp_path / "tmp", max_bytes=sizes[0] + sizes[1] + 10)
    a, b, c = _id(10), _id(11), _id(12)
    store.put(a, dag_bytes[0], {})
    store.put(b, dag_bytes[1], {})
    past = time.time() - 100
    os.utime(store.dag_path(a), (past, past))
    os.utime(store.dag_path(b), (past + 1, past + 1))
    store.touch(a)  # a is now the most recently used
    store.put(c, dag_bytes[0], {})
    evicted = store.enforce_quota(protect={c})
    assert evicted == [b]
    assert store.has(a)
    assert store.has(c)
    assert not store.has(b)

    # A DAG being served holds a shared lock: the evictor skips it.
    cache = DagCache(store, max_entries=4, touch_seconds=3600)
    served = cache.acquire(a)
    assert served is not None
    os.utime(store.dag_path(a), (past, past))
    store.put(b, dag_bytes[2], {})
    gone = store.enforce_quota(protect={b})
    assert a not in gone
    assert c in gone
    assert bytes(served.view[:8]) == b"SVDAG\r\n\x1a"
    cache.release(served)
    assert store.enforce_quota(protect={b}) == [a]
    assert cache.acquire(a) is None  # the cache notices the eviction
    cache.close()


def test_http_quota_evicts_and_forgets(tmp_path: Path, dag_bytes: list[bytes]) -> None:
    svc = Service(tmp_path / "data", {"SVDAG_STORE_MAX_BYTES": str(len(dag_bytes[2]) + 100)})
    try:
        svc.start_api()
        svc.start_worker()
        first = svc.upload(variant("suzanne.obj", "q1"), "s.obj", depth=6).json()["id"]
        assert svc.wait_job(first)["status"] == "done"
        assert svc.http.get(f"/dag/{first}").status_code == 200
        second = svc.upload(variant("suzanne.obj", "q2"), "s.obj", depth=6).json()["id"]
        assert svc.wait_job(second)["status"] == "done"
        assert svc.http.get(f"/dag/{second}").status_code == 200
        assert svc.http.get(f"/dag/{first}").status_code == 404
        assert svc.http.get(f"/jobs/{first}").status_code == 404
        again = svc.upload(variant("suzanne.obj", "q1"), "s.obj", depth=6)
        assert again.status_code == 202
        assert again.json()["id"] == first
        assert svc.wait_job(first)["status"] == "done"
    finally:
        svc.close()
