"""``POST /build`` of a voxel grid (``.binvox``, ``.vdb``, an ooc_svo_builder octree zip):
its type, its checks and the depth it is built at.

A grid is built voxel for voxel, never resampled, so its depth is its own: the smallest
whose cube holds the grid when the form gives none, else the form's, which must hold
the grid (the grid then lies in the cube's low corner). Its headers are always read at
upload (a few kilobytes, in the checker process) to know that depth; every voxel is
read too when the file is at most ``SVDAG_CHECK_UPLOAD_MAX_BYTES``. Bounds and colours
are the mesh's options and are refused for a grid.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import anyio

from svdag_service.api.deps import Services
from svdag_service.api.problems import Problem
from svdag_service.api.upload_check import checked_upload
from svdag_service.builder.grid_inputs import GRID_TYPES, zip_holds_octree
from svdag_service.builder.mesh import MeshError
from svdag_service.builder.mesh_check import CheckRequest
from svdag_service.builder.mesh_errors import MeshTooLarge

__all__ = ["DEPTH_TEXT", "GRID_TYPES", "grid_depth", "upload_type"]

DEPTH_TEXT = (
    "the grid is 2^depth voxels on a side. For a voxel grid (binvox, vdb, an octree zip) "
    "the voxels are the grid's own: by default the smallest depth whose cube holds it; a "
    "depth given must hold it (the grid then lies in the cube's low corner), else 422"
)


async def upload_type(file_type: str, path: Path) -> str:
    """``octree`` for a zip of an ooc_svo_builder octree, else ``file_type``."""
    if file_type != "zip":
        return file_type
    try:
        octree = await anyio.to_thread.run_sync(zip_holds_octree, path)
    except MeshTooLarge as exc:
        raise Problem(413, str(exc), title="Upload too large") from None
    except MeshError as exc:
        raise Problem(422, str(exc), title="Unusable upload") from None
    return "octree" if octree else "zip"


def _refuse_mesh_options(kind: str, fields: Mapping[str, str], extra: dict[str, Any]) -> None:
    if fields.get("bounds") not in (None, ""):
        raise Problem(422, f"bounds apply to meshes; a {kind} grid places its own voxels")
    if extra.get("colors"):
        raise Problem(422, f"colors apply to meshes; a {kind} grid has no colours to keep")


def _check(request: CheckRequest, services: Services) -> int:
    """The grid's own depth, from the checker; Problems for what is wrong."""
    summary = checked_upload(request, services.settings, "Voxel grid")
    if summary.depth is None:
        raise Problem(503, "the upload check gave no depth for the grid")
    return summary.depth


async def grid_depth(
    kind: str,
    path: Path,
    size: int,
    depth: int | None,
    fields: Mapping[str, str],
    extra: dict[str, Any],
    services: Services,
) -> int:
    """The depth the grid at ``path`` (``size`` bytes) is built at (module docstring).

    Args:
        depth: the form's depth (checked against the settings' range), or None.
        fields, extra: the form's fields and colour options (refused for a grid).
    """
    _refuse_mesh_options(kind, fields, extra)
    settings = services.settings
    full = size <= settings.check_upload_max_bytes
    request = CheckRequest(str(path), kind, depth or settings.default_depth, full=full)
    own = await anyio.to_thread.run_sync(_check, request, services, limiter=services.check_limiter)
    if own > settings.max_depth:
        raise Problem(
            413,
            f"the {kind} grid needs depth {own}; the service builds at most {settings.max_depth}",
            title="Voxel grid too large",
        )
    if depth is None:
        return max(own, settings.min_depth)
    if depth < own:
        raise Problem(
            422,
            f"depth {depth} is too small for the {kind} grid: it needs {own} or more "
            f"({1 << own} voxels a side); leave depth out to build at the grid's own",
        )
    return depth
