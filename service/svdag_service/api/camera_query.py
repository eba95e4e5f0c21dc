"""The camera's query parameters, shared by ``render.png`` and ``/camera`` (one camera,
one declaration of its bounds)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Query

Width = Annotated[int, Query(ge=1, le=4096, description="pixels")]
Height = Annotated[int, Query(ge=1, le=4096, description="pixels")]
Azimuth = Annotated[
    float, Query(description="degrees about the vertical (y) axis; 0 looks from +z")
]
Elevation = Annotated[float, Query(ge=-90, le=90, description="degrees above the horizon")]
Fov = Annotated[float, Query(gt=0, lt=180, description="vertical field of view, degrees")]
Framing = Annotated[
    Literal["box", "grid"],
    Query(description="what the camera frames: the set voxels' box, or the whole grid"),
]
