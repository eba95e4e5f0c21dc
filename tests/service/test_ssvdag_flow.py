"""An SSVDAG build end to end: POST /build encoding=ssvdag → the worker's builder → an
SSVDAG file that the client reads as the plain build's voxels, colours included, with
the stats of both sizes; a bad encoding is a 422 problem."""

from __future__ import annotations

import numpy as np

from svdag import DAG
from tests.live_service import Service

from .conftest import mesh_bytes
from .test_colors_flow import _red_and_blue_ply
from .test_grid_uploads import _export_bytes, random_dag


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
