"""An SSVDAG build end to end: POST /build encoding=ssvdag → the worker's builder → an
SSVDAG file that the client reads as the plain build's voxels, colours included, with
the stats of both sizes, and that the service traces and renders as the plain build
(colours too); a bad encoding is a 422 problem."""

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


def assert_rays_and_render(service: Service, dag_id: str, plain_id: str, plain: DAG) -> None:
    """Rays and render.png of an SSVDAG DAG answer what the plain DAG's do (its colours
    included), and the rays hit the client's voxels."""
    rng = np.random.default_rng(1)
    side = plain.grid.voxel_size * plain.resolution
    lo = np.asarray(plain.grid.origin)
    o = lo + rng.uniform(-0.5, 1.5, size=(32, 3)) * side
    d = lo + rng.uniform(0.0, 1.0, size=(32, 3)) * side - o
    body = {"origins": o.tolist(), "directions": d.tolist()}
    answers = []
    for dag in (dag_id, plain_id):
        rays = service.http.post(f"/dag/{dag}/rays", json=body)
        picture = service.http.get(f"/dag/{dag}/render.png", params={"width": 32, "height": 32})
        assert rays.status_code == picture.status_code == 200, (rays.text, picture.text)
        answers.append((rays.json(), picture.content))
    assert answers[0] == answers[1]
    assert ("color" in answers[0][0]) == plain.has_colors
    _, voxel = plain.raycast(o, d)
    got = [v if v is not None else [-1, -1, -1] for v in answers[0][0]["voxel"]]
    assert np.array_equal(np.asarray(got), voxel)
    assert any(v is not None for v in answers[0][0]["voxel"])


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
    assert_rays_and_render(service, sym["id"], plain["id"], flat)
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
    assert_rays_and_render(service, sym["id"], plain["id"], flat)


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
