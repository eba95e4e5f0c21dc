"""Upload → poll → download, duplicates, conditional and range requests, listing, OpenAPI."""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor

from svdag import format as svdag_format
from tests.live_service import Service

from .conftest import mesh_bytes, variant

PROBLEM = "application/problem+json"


def test_upload_poll_download(service: Service) -> None:
    r = service.upload(mesh_bytes("suzanne.obj"), "suzanne.obj", depth=6)
    assert r.status_code in (200, 202), r.text
    job = r.json()
    if r.status_code == 202:
        assert r.headers["location"] == f"/jobs/{job['id']}"
        assert job["status"] in ("queued", "running", "done")
    assert len(job["id"]) == 64
    done = service.wait_job(job["id"])
    assert done["status"] == "done", done
    assert done["progress"] == 1.0
    assert done["created_at"]
    assert done["started_at"]
    assert done["finished_at"]
    assert done["links"]["dag"] == f"/dag/{job['id']}"

    dag = service.http.get(done["links"]["dag"])
    assert dag.status_code == 200
    assert dag.headers["content-type"] == "application/octet-stream"
    assert dag.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert dag.headers["etag"] == '"' + hashlib.sha256(dag.content).hexdigest() + '"'
    assert dag.headers["content-disposition"] == f'attachment; filename="{job["id"]}.svdag"'
    f = svdag_format.decode(dag.content)
    nodes = svdag_format.to_nodes(f)
    assert f.header["depth"] == 6
    assert svdag_format.is_minimal(nodes)
    assert f.header["voxels"] > 0

    stats = service.http.get(done["links"]["stats"]).json()
    assert stats["size"] == len(dag.content)
    assert stats["stats"]["depth"] == 6
    assert stats["stats"]["voxels"] == f.header["voxels"]
    assert stats["created_at"]
    assert stats["finished_at"]


def test_duplicate_upload_no_second_job(service: Service) -> None:
    data = variant("stanford_bunny.obj", "dup")
    first = service.upload(data, "bunny.obj", depth=9)
    assert first.status_code == 202, first.text
    again = service.upload(data, "bunny.obj", depth=9)
    assert again.status_code in (200, 202)
    assert again.json()["id"] == first.json()["id"]
    done = service.wait_job(first.json()["id"])
    assert done["status"] == "done"
    third = service.upload(data, "other-name.obj", depth=9)
    assert third.status_code == 200
    assert third.json()["status"] == "done"
    assert third.json()["attempts"] == 1  # built once
    # other options, other id
    other = service.upload(data, "bunny.obj", depth=8)
    assert other.json()["id"] != first.json()["id"]
    service.wait_job(other.json()["id"])


def test_concurrent_identical_uploads_share_one_job(service: Service) -> None:
    data = variant("suzanne.obj", "same-20")
    with ThreadPoolExecutor(20) as pool:
        answers = list(pool.map(lambda _: service.upload(data, "s.obj", depth=5), range(20)))
    assert all(a.status_code in (200, 202) for a in answers), [a.text for a in answers]
    ids = {a.json()["id"] for a in answers}
    assert len(ids) == 1
    done = service.wait_job(ids.pop())
    assert done["status"] == "done"
    assert done["attempts"] == 1


def test_twenty_concurrent_uploads(service: Service) -> None:
    def submit(i: int) -> str:
        r = service.upload(variant("suzanne.obj", f"c{i}"), f"s{i}.obj", depth=5)
        assert r.status_code == 202, r.text
        return str(r.json()["id"])

    with ThreadPoolExecutor(20) as pool:
        ids = list(pool.map(submit, range(20)))
    assert len(set(ids)) == 20
    for job_id in ids:
        assert service.wait_job(job_id)["status"] == "done"
        body = service.http.get(f"/dag/{job_id}").content
        svdag_format.to_nodes(svdag_format.decode(body))


def _done_id(service: Service) -> str:
    r = service.upload(mesh_bytes("suzanne.obj"), "suzanne.obj", depth=6)
    job_id = str(r.json()["id"])
    assert service.wait_job(job_id)["status"] == "done"
    return job_id


def test_conditional_and_range_requests(service: Service) -> None:
    job_id = _done_id(service)
    full = service.http.get(f"/dag/{job_id}")
    etag = full.headers["etag"]
    size = len(full.content)

    r = service.http.get(f"/dag/{job_id}", headers={"If-None-Match": etag})
    assert r.status_code == 304
    assert r.content == b""
    assert r.headers["etag"] == etag
    r = service.http.get(f"/dag/{job_id}", headers={"If-None-Match": '"other", ' + etag})
    assert r.status_code == 304
    r = service.http.get(f"/dag/{job_id}", headers={"If-None-Match": '"other"'})
    assert r.status_code == 200

    r = service.http.get(f"/dag/{job_id}", headers={"Range": "bytes=0-15"})
    assert r.status_code == 206
    assert r.content == full.content[:16] == b"SVDAG\r\n\x1a" + full.content[8:16]
    assert r.headers["content-range"] == f"bytes 0-15/{size}"
    r = service.http.get(f"/dag/{job_id}", headers={"Range": "bytes=-100"})
    assert r.status_code == 206
    assert r.content == full.content[-100:]
    r = service.http.get(f"/dag/{job_id}", headers={"Range": f"bytes=100-{size + 50}"})
    assert r.status_code == 206
    assert r.content == full.content[100:]
    r = service.http.get(f"/dag/{job_id}", headers={"Range": f"bytes={size}-"})
    assert r.status_code == 416
    assert r.headers["content-type"] == PROBLEM
    assert r.headers["content-range"] == f"bytes */{size}"
    r = service.http.get(f"/dag/{job_id}", headers={"Range": "bytes=0-1", "If-Range": '"stale"'})
    assert r.status_code == 200
    assert r.content == full.content
    r = service.http.head(f"/dag/{job_id}")
    assert r.status_code == 200
    assert int(r.headers["content-length"]) == size


def test_unknown_ids_are_404_problems(service: Service) -> None:
    for path in ("/dag/" + "0" * 64, "/dag/nope", "/dag/" + "0" * 64 + "/stats", "/jobs/nope"):
        r = service.http.get(path)
        assert r.status_code == 404, path
        assert r.headers["content-type"] == PROBLEM
        body = r.json()
        assert body["status"] == 404
        assert body["title"]
        assert body["detail"]


def test_failed_build_gives_422_on_dag(service: Service) -> None:
    # Over the at-upload parse limit (64 KiB here): told by a failed job, not at upload.
    garbage = b"v 1 2 3\n" * 10000 + b"nothing here is a face\n"
    r = service.upload(garbage, "big.obj", depth=5)
    assert r.status_code == 202, r.text
    job = service.wait_job(r.json()["id"])
    assert job["status"] == "failed"
    assert "no triangles" in job["error"]
    dag = service.http.get(f"/dag/{job['id']}")
    assert dag.status_code == 422
    assert dag.headers["content-type"] == PROBLEM
    assert "no triangles" in dag.json()["detail"]
    assert service.http.get(f"/dag/{job['id']}/stats").status_code == 422


def test_dags_listing_newest_first_paginated(service: Service) -> None:
    ids = []
    for i in range(3):
        r = service.upload(variant("suzanne.obj", f"list{i}"), "s.obj", depth=5)
        ids.append(r.json()["id"])
        service.wait_job(ids[-1])
    seen: list[str] = []
    cursor = None
    for _ in range(100):
        params = {"limit": 2} | ({"cursor": cursor} if cursor else {})
        page = service.http.get("/dags", params=params).json()
        assert len(page["items"]) <= 2
        seen.extend(item["id"] for item in page["items"])
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert len(seen) == len(set(seen))
    positions = [seen.index(i) for i in ids]
    assert positions == sorted(positions, reverse=True)  # newest first
    r = service.http.get("/dags", params={"cursor": "garbage!"})
    assert r.status_code == 422
    assert r.headers["content-type"] == PROBLEM
    assert service.http.get("/dags", params={"limit": 0}).status_code == 422


def test_health_and_readiness(service: Service) -> None:
    assert service.http.get("/healthz").json() == {"status": "ok"}
    ready = service.http.get("/readyz")
    assert ready.status_code == 200, ready.text
    assert set(ready.json()["checks"]) == {"queue", "store", "opencl"}


def test_openapi_declares_every_code(service: Service) -> None:
    doc = service.http.get("/openapi.json").json()
    paths = doc["paths"]
    expect = {
        ("/build", "post"): {"200", "202", "413", "415", "422"},
        ("/jobs/{job_id}", "get"): {"200", "404"},
        ("/dag/{dag_id}", "get"): {"200", "206", "304", "404", "409", "416", "422"},
        ("/dag/{dag_id}/stats", "get"): {"200", "404", "409", "422"},
        ("/dags", "get"): {"200", "422"},
        ("/dag/{dag_id}/rays", "post"): {"200", "404", "409", "413", "415", "422", "503"},
        ("/dag/{dag_id}/render.png", "get"): {"200", "304", "404", "409", "422", "503"},
        ("/healthz", "get"): {"200"},
        ("/readyz", "get"): {"200", "503"},
    }
    for (path, method), codes in expect.items():
        responses = paths[path][method]["responses"]
        assert codes <= set(responses), (path, method, set(responses))
        for code, resp in responses.items():
            if code.startswith(("4", "5")):
                assert PROBLEM in resp["content"], (path, code)
    form = paths["/build"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert set(form["properties"]) == {
        "mesh", "depth", "bounds", "colors", "color_error", "encoding",
    }  # fmt: skip
    assert form["properties"]["encoding"]["enum"] == ["svdag", "ssvdag"]
    rays = paths["/dag/{dag_id}/rays"]["post"]
    assert set(rays["requestBody"]["content"]) == {"application/x-npy", "application/json"}
    assert set(rays["responses"]["200"]["content"]) == {"application/x-npy", "application/json"}
    render = paths["/dag/{dag_id}/render.png"]["get"]
    assert set(render["responses"]["200"]["content"]) == {"image/png"}
    assert {p["name"] for p in render["parameters"]} >= {
        "width",
        "height",
        "azimuth",
        "elevation",
        "fov",
        "shadows",
        "ao",
    }
