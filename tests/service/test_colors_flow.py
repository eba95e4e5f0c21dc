"""A colour build end to end: POST /build colors=true → the worker's builder → a version 2
file whose colours the client reads, and the rays answer carries them."""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from svdag import DAG
from tests.live_service import Service

from .conftest import mesh_bytes


def _red_and_blue_ply() -> bytes:
    """Suzanne with vertex colours: red where x < its centre, blue elsewhere."""
    mesh: Any = trimesh.load(
        trimesh.util.wrap_as_stream(mesh_bytes("suzanne.obj")), "obj", force="mesh"
    )
    centre = mesh.bounds.mean(axis=0)[0]
    left = mesh.vertices[:, 0] < centre
    rgba = np.where(left[:, None], [[255, 0, 0, 255]], [[0, 0, 255, 255]]).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba)
    return bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))


def test_a_colour_build_through_the_service(service: Service) -> None:
    ply = _red_and_blue_ply()
    plain = service.upload(ply, "colored.ply", depth=6).json()
    colored = service.upload(ply, "colored.ply", depth=6, colors="true", color_error="0").json()
    assert plain["id"] != colored["id"]
    for job in (plain, colored):
        assert service.wait_job(job["id"])["status"] == "done"

    without = DAG(service.http.get(f"/dag/{plain['id']}").content)
    dag = DAG(service.http.get(f"/dag/{colored['id']}").content)
    assert not without.has_colors
    assert dag.has_colors
    assert dag.version == 2
    assert dag.voxels == without.voxels
    voxels = np.concatenate(list(dag.iter_voxels()))
    rgb = dag.colors(voxels).astype(np.int64)
    # Far from the colour edge, the sampled colours are the vertex colours'.
    x = voxels[:, 0]
    lo, hi = np.percentile(x, 10), np.percentile(x, 90)
    assert (rgb[x <= lo] == [255, 0, 0]).all()
    assert (rgb[x >= hi] == [0, 0, 255]).all()
    stats = service.http.get(f"/dag/{colored['id']}/stats").json()["stats"]
    assert stats["colors"]["count"] == dag.voxels
    assert stats["colors"]["max_error"] == 0
