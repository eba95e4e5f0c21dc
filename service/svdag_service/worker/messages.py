"""The messages between the worker and its builder child, over one duplex pipe.

The worker sends :class:`BuildRequest`; the child answers :class:`Ready` once, when its
OpenCL programs are loaded, and then for each request any number of :class:`Progress`
and one :class:`Done` or :class:`Failed`. The DAG's bytes follow :class:`Done` with
``Connection.send_bytes``: pickled, a gigabyte-sized file would be copied once more on
each side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypeAlias


@dataclass(frozen=True)
class BuildRequest:
    """Build one uploaded mesh.

    Attributes:
        path: the mesh file.
        depth: the grid is ``2^depth`` voxels a side.
        file_type: the mesh type (``obj``, ``stl``, ...); ``None`` to tell it from the file.
        bounds: ``(x, y, z, side)`` of the grid cube in mesh units; ``None``: around the mesh.
        test_rays: rays traced through the DAG after the build (0: none).
        test_ray_sample: how many of them are checked against the mesh (``stats["rays"]``).
        colors: keep the mesh's colours (a version 2 file).
        color_error: with ``colors``, the per-channel error bound of the stored colours.
        encoding: the file's encoding, ``svdag`` (plain) or ``ssvdag``.
    """

    path: str
    depth: int
    file_type: str | None = None
    bounds: tuple[float, float, float, float] | None = None
    test_rays: int = 0
    test_ray_sample: int = 0
    colors: bool = False
    color_error: int = 0
    encoding: str = "svdag"


@dataclass(frozen=True)
class Ready:
    """The child has loaded its OpenCL programs on ``device`` and takes requests."""

    device: str


@dataclass(frozen=True)
class Progress:
    """The build is in ``stage`` (``load``, ``voxelize``, ..., ``trace``), ``fraction``
    (0..1) of the whole job done."""

    stage: str
    fraction: float


@dataclass(frozen=True)
class Done:
    """The build succeeded; its ``.svdag`` bytes follow as one ``send_bytes`` message.

    Attributes:
        stats: the build's statistics (JSON-ready; ``rays`` when test rays were traced).
    """

    stats: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Failed:
    """The build failed; ``message`` says why, for a person."""

    message: str


FromChild: TypeAlias = Ready | Progress | Done | Failed
"""What the builder child sends."""
