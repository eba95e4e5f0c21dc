"""The upload check of ``POST /build`` as problems: the checker's verdict on a mesh or a
voxel grid, turned into the status codes the API answers."""

from __future__ import annotations

from svdag_service.api.problems import Problem
from svdag_service.builder.mesh import MeshError
from svdag_service.builder.mesh_check import (
    CheckerUnavailable,
    CheckRequest,
    MeshSummary,
    check_upload,
)
from svdag_service.builder.mesh_errors import MeshReaderMissing, MeshTooLarge
from svdag_service.settings import Settings


def checked_upload(request: CheckRequest, settings: Settings, noun: str) -> MeshSummary:
    """Parse the upload where limits hold (a checker process) and return its summary.

    Raises:
        Problem: 413 too large, 422 unusable, 500 a reader is missing, 503 no checker;
            the titles name ``noun`` ("Mesh", "Voxel grid").
    """
    try:
        return check_upload(request, settings)
    except MeshTooLarge as exc:
        raise Problem(413, str(exc), title=f"{noun} too large") from None
    except MeshReaderMissing as exc:
        raise Problem(500, str(exc), title=f"{noun} reader unavailable") from None
    except MeshError as exc:
        raise Problem(422, str(exc), title=f"Unusable {noun.lower()}") from None
    except CheckerUnavailable as exc:
        raise Problem(503, str(exc), title=f"{noun} check unavailable") from None
