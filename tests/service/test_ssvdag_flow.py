"""An SSVDAG build end to end: POST /build encoding=ssvdag → the worker's builder → an
SSVDAG file that the client reads as the plain build's voxels, colours included, with
the stats of both sizes; a bad encoding is a 422 problem."""

from __future__ import annotations

import numpy as np
import pytest

import svdag
from svdag import DAG, FormatError
from tests.live_service import Service
from tests.paths import MESHES

from .conftest import mesh_bytes
from .test_colors_flow import _red_and_blue_ply
from .test_grid_uploads import _export_bytes, random_dag


def assert_rays_and_render(service: Service, dag_id: str, plain: DAG) -> None:
    """Rays and render.png of an SSVDAG DAG: the plain DAG's hits, or a problem+json
    answer (4xx) that says why, never a server error."""
    rng = np.random.default_rng(1)
    side = plain.grid.voxel_size * plain.resolution
    lo = np.asarray(plain.grid.origin)
    o = lo + rng.uniform(-0.5, 1.5, size=(32, 3)) * side
    d = lo + rng.uniform(0.0, 1.0, size=(32, 3)) * side - o
    body = {"origins": o.tolist(), "directions": d.tolist()}
    for answer in (
        service.http.post(f"/dag/{dag_id}/rays", json=body),
        service.http.get(f"/dag/{dag_id}/render.png", params={"width": 32, "height": 32}),
    ):
        assert answer.status_code < 500, answer.text
        if answer.status_code >= 400:
            assert answer.headers["content-type"].startswith("application/problem+json")
    rays = service.http.post(f"/dag/{dag_id}/rays", json=body)
    if rays.status_code == 200:
        _, voxel = plain.raycast(o, d)
        got = [v if v is not None else [-1, -1, -1] for v in rays.json()["voxel"]]
        assert np.array_equal(np.asarray(got), voxel)


def test_an_ssvdag_build_through_the_service(service: Service) -> None:
    obj = mesh_bytes("suzanne.obj")
    plain = service.upload(obj, "suzanne.obj", depth=6).json()
    same = service.upload(obj, "suzanne.obj", depth=6, encoding="svdag").json()
    sym = service.upload(obj, "suzanne.obj", depth=6, encoding="ssvdag").json()
    assert same["id"] == plain["id"]  # the default adds nothing to the content address
    assert sym["id"] != plain["id"]
    assert sym["options"]["encoding"] == "ssvdag"
    assert plain["options"]["encoding"] == "svdag"
    for job in (plain, sym):
        assert service.wait_job(job["id"])["status"] == "done"

    flat = DAG(service.http.get(f"/dag/{plain['id']}").content)
    dag = DAG(service.http.get(f"/dag/{sym['id']}").content)
    assert dag.header["encoding"] == "ssvdag"
    assert np.array_equal(dag.to_dense(), flat.to_dense())
    stats = service.http.get(f"/dag/{sym['id']}/stats").json()["stats"]
    assert stats["encoding"] == "ssvdag"
    assert stats["svdag_bytes"] == flat.nbytes
    assert stats["dag_bytes"] == dag.nbytes < flat.nbytes
    assert stats["symmetry_ratio"] == stats["dag_bytes"] / stats["svdag_bytes"]
    flat_stats = service.http.get(f"/dag/{plain['id']}/stats").json()["stats"]
    assert flat_stats["encoding"] == "svdag"
    assert_rays_and_render(service, sym["id"], flat)
    with pytest.raises(FormatError, match="'ssvdag' is not the plain layout"):
        svdag.open_remote(f"{service.url}/dag/{sym['id']}")  # it reads words in place
    with svdag.Client(service.url, cache_dir=False) as client:
        assert np.array_equal(client.dag(sym["id"]).to_dense(), flat.to_dense())
        job = client.build(MESHES / "suzanne.obj", depth=6, encoding="ssvdag", wait=False)
        assert job.id == sym["id"]  # the same form as the upload's
        built = client.build(MESHES / "suzanne.obj", depth=5, encoding="ssvdag", timeout=600)
        assert built.header["encoding"] == "ssvdag"


def test_an_ssvdag_colour_build_through_the_service(service: Service) -> None:
    ply = _red_and_blue_ply()
    form = {"depth": 6, "colors": "true"}
    plain = service.upload(ply, "colored.ply", **form).json()
    sym = service.upload(ply, "colored.ply", **form, encoding="ssvdag").json()
    for job in (plain, sym):
        assert service.wait_job(job["id"])["status"] == "done"
    flat = DAG(service.http.get(f"/dag/{plain['id']}").content)
    dag = DAG(service.http.get(f"/dag/{sym['id']}").content)
    assert dag.header["encoding"] == "ssvdag"
    assert dag.has_colors
    voxels = np.concatenate(list(flat.iter_voxels()))
    assert np.array_equal(np.concatenate(list(dag.iter_voxels())), voxels)
    assert np.array_equal(dag.colors(voxels), flat.colors(voxels))
    assert_rays_and_render(service, sym["id"], flat)


def test_a_bad_encoding_is_a_422_problem(service: Service) -> None:
    answer = service.upload(mesh_bytes("suzanne.obj"), "suzanne.obj", depth=5, encoding="zip")
    assert answer.status_code == 422
    assert answer.headers["content-type"].startswith("application/problem+json")
    assert "encoding must be one of svdag, ssvdag" in answer.json()["detail"]


def test_a_voxel_grid_builds_as_an_ssvdag_too(service: Service) -> None:
    source = random_dag(5, seed=9)
    data = _export_bytes(source)
    plain = service.upload(data, "g.binvox").json()
    sym = service.upload(data, "g.binvox", encoding="ssvdag").json()
    assert sym["id"] != plain["id"]
    for job in (plain, sym):
        assert service.wait_job(job["id"])["status"] == "done"
    flat = DAG(service.http.get(f"/dag/{plain['id']}").content)
    dag = DAG(service.http.get(f"/dag/{sym['id']}").content)
    assert dag.header["encoding"] == "ssvdag"
    assert dag.header["source"] == flat.header["source"]
    assert np.array_equal(dag.to_dense(), flat.to_dense())
    assert dag.voxels == source.voxels
    stats = service.http.get(f"/dag/{sym['id']}/stats").json()["stats"]
    assert stats["svdag_bytes"] == flat.nbytes
