"""What the client sends and reads back: request bodies and queries, and answer bodies.

Requests: the multipart mesh upload, the ``.npy`` rays, the render query. Answers:
the ``.npy`` hits, and the check of a DAG file downloaded to disk.
"""

from __future__ import annotations

import io
import mmap
import operator
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
from numpy.typing import ArrayLike, NDArray

import svdag.format as fmt
from svdag.exceptions import APIError, FormatError

MeshInput = str | os.PathLike[str] | bytes | bytearray | memoryview | IO[bytes] | Any
"""A path, the file's bytes, a binary file object, or a ``trimesh.Trimesh``."""


def mesh_part(mesh: MeshInput) -> tuple[str, bytes | IO[bytes], str]:
    """The multipart ``mesh`` field: (file name, bytes or open binary file, media type).

    The server tells the mesh type by the name's extension, else by sniffing the bytes.
    """
    octet = "application/octet-stream"
    if isinstance(mesh, bytes | bytearray | memoryview):
        return "mesh", bytes(mesh), octet
    if isinstance(mesh, str | os.PathLike):
        path = Path(mesh)
        return path.name, path.read_bytes(), octet
    trimesh = sys.modules.get("trimesh")
    if trimesh is not None and isinstance(mesh, trimesh.Trimesh):
        data = mesh.export(file_type="ply")
        return "mesh.ply", data if isinstance(data, bytes) else bytes(data), octet
    if hasattr(mesh, "read"):
        name = getattr(mesh, "name", None)
        filename = Path(name).name if isinstance(name, str) and name else "mesh"
        if isinstance(mesh, io.TextIOBase):
            raise TypeError("the mesh file object must be opened in binary mode ('rb')")
        return filename, mesh, octet
    raise TypeError(
        "mesh must be a path, bytes, a binary file object or a trimesh.Trimesh, "
        f"not {type(mesh).__name__}"
    )


@dataclass(frozen=True)
class BuildChoices:
    """What ``POST /build`` is asked to build.

    Attributes:
        depth: the grid is ``2^depth`` voxels on a side.
        bounds: ``(x, y, z, side)`` of the grid cube in mesh units; ``None``: fitted.
        colors: keep the mesh's colours.
        color_error: with ``colors``, the per-channel error bound (0: lossless).
        encoding: the file's encoding, ``"svdag"`` (plain) or ``"ssvdag"`` (minimal
            under mirrors, about half the bytes).
    """

    depth: int = 10
    bounds: Sequence[float] | None = None
    colors: bool = False
    color_error: int = 0
    encoding: str = "svdag"

    def form(self) -> dict[str, str]:
        """The form fields; options at their defaults are left out."""
        form = {"depth": str(operator.index(self.depth))}
        if self.bounds is not None:
            values = [float(v) for v in self.bounds]
            if len(values) != 4:
                raise ValueError(f"bounds must be (x, y, z, side), not {len(values)} numbers")
            form["bounds"] = ",".join(repr(v) for v in values)
        if self.colors:
            form["colors"] = "true"
            form["color_error"] = str(operator.index(self.color_error))
        elif self.color_error:
            raise ValueError("color_error needs colors=True")
        if self.encoding not in ("svdag", "ssvdag"):
            raise ValueError(f"encoding must be 'svdag' or 'ssvdag', not {self.encoding!r}")
        if self.encoding != "svdag":
            form["encoding"] = self.encoding
        return form


def rays_npy(origins: ArrayLike, directions: ArrayLike) -> bytes:
    """The ``.npy`` body of ``POST /dag/{id}/rays``: float32 (n, 6), ``ox oy oz dx dy dz``.

    ``origins`` and ``directions`` are (n, 3) (or broadcast to it, e.g. one origin).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise ValueError(
            f"origins and directions must be (n, 3) arrays, not {o.shape} and {d.shape}"
        )
    o, d = np.broadcast_arrays(o.reshape(-1, 3), d.reshape(-1, 3))
    rays = np.concatenate([o, d], axis=1).astype("<f4")
    buf = io.BytesIO()
    np.save(buf, rays, allow_pickle=False)
    return buf.getvalue()


def hits_of(response: httpx.Response, path: str) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """``(t (n,) float32, voxel (n, 3) int32)`` of an ``.npy`` answer of records t, voxel."""
    try:
        records = np.load(io.BytesIO(response.content), allow_pickle=False)
        t = np.ascontiguousarray(records["t"], dtype=np.float32).reshape(-1)
        voxel = np.ascontiguousarray(records["voxel"], dtype=np.int32).reshape(-1, 3)
    except (ValueError, KeyError, IndexError, TypeError, EOFError, OSError) as exc:
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"POST {path} did not answer an .npy array of records t, voxel ({exc})",
        ) from None
    return t, voxel


def render_params(
    width: int | None,
    height: int | None,
    azimuth: float | None,
    elevation: float | None,
    fov: float | None,
    shadows: bool | None,
    ao: int | None,
    samples: int | None = None,
    framing: str | None = None,
) -> dict[str, str | int]:
    """The query of ``GET /dag/{id}/render.png``: the given parameters (server defaults
    for the others)."""
    params: dict[str, str | int] = {}
    if framing is not None:
        params["framing"] = str(framing)
    for name, value in (("width", width), ("height", height), ("ao", ao), ("samples", samples)):
        if value is not None:
            params[name] = operator.index(value)
    for name, angle in (("azimuth", azimuth), ("elevation", elevation), ("fov", fov)):
        if angle is not None:
            params[name] = repr(float(angle))
    if shadows is not None:
        params["shadows"] = "true" if shadows else "false"
    return params


def check_file(path: Path, dag_id: str) -> None:
    """Magic, header and crc of a downloaded file, read through a memory map."""
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
            view = memoryview(m)
            try:
                fmt.decode(view)  # the result (a view of the map) is dropped at once
            finally:
                view.release()
    except FormatError as exc:
        raise FormatError(f"the server sent a malformed .svdag file for {dag_id}: {exc}") from exc
    except (ValueError, OSError) as exc:  # an empty file cannot be mapped
        raise FormatError(f"the server sent a malformed .svdag file for {dag_id}: {exc}") from None
