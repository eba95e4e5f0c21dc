"""Loading triangle meshes: OBJ, PLY, STL, OFF, GLB and glTF, through trimesh.

Everything is read from the given bytes (or the given file) alone: when
``allow_external`` is false no other file is ever opened (an OBJ's ``mtllib``, a
glTF's external ``uri``), which is what the service needs for uploads. Scenes are
flattened with their transforms applied. The result is a plain array of triangles.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.builder.mesh_limits import check_declared_sizes, reader_failure

__all__ = ["SUPPORTED_TYPES", "MeshError", "MeshTooLarge", "detect_type", "load_triangles"]

SUPPORTED_TYPES = ("obj", "ply", "stl", "off", "glb", "gltf")


class _NoFiles:
    """A trimesh resolver that refuses every file but the one given."""

    def get(self, name: str) -> bytes:
        raise MeshError(f"the mesh refers to another file ({name!r}); upload a self-contained mesh")

    def namespaced(self, namespace: str) -> _NoFiles:
        return self

    def write(self, name: str, data: Any) -> None:
        raise MeshError("writing files is not allowed")

    def keys(self) -> list[str]:
        return []

    def __contains__(self, name: object) -> bool:
        return False

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)


def detect_type(data: bytes, filename: str | None = None) -> str:
    """The mesh type of ``data``: from the file name's extension, else sniffed from the bytes.

    Raises:
        MeshError: the extension is not a supported one, or the bytes match no type.
    """
    named = _type_of_name(filename) if filename else None
    if named:
        return named
    head = data[:512]
    sniffed = _sniff_header(data, head) or _sniff_stl(data, head) or _sniff_obj(head)
    if sniffed is None:
        raise MeshError(
            "cannot tell the mesh type from its bytes; name the file with one of "
            + ", ".join("." + t for t in SUPPORTED_TYPES)
        )
    return sniffed


def _type_of_name(filename: str) -> str | None:
    """The type a file name's extension names; ``None`` without an extension."""
    suffix = Path(filename).suffix.lower().lstrip(".")
    if not suffix:
        return None
    if suffix not in SUPPORTED_TYPES:
        raise MeshError(
            f"unsupported mesh type {suffix!r} (from {filename!r}); "
            f"supported: {', '.join(SUPPORTED_TYPES)}"
        )
    return suffix


def _sniff_header(data: bytes, head: bytes) -> str | None:
    """GLB, PLY, OFF or glTF by the first bytes (``head``: the first 512 of ``data``)."""
    if head[:4] == b"glTF":
        return "glb"
    text = head.lstrip()
    if text[:3].lower() == b"ply":
        return "ply"
    if text[:3] == b"OFF" or text[:4] in (b"COFF", b"NOFF") or text[:5] == b"STOFF":
        return "off"
    if text[:1] == b"{" and b'"asset"' in data[:65536]:
        return "gltf"
    return None


def _sniff_stl(data: bytes, head: bytes) -> str | None:
    """STL: binary (the size its triangle count gives) or ASCII (``solid``)."""
    if len(data) >= 84:
        (count,) = np.frombuffer(data[80:84], dtype="<u4")
        if len(data) == 84 + 50 * int(count):
            return "stl"
    return "stl" if head.lstrip()[:5].lower() == b"solid" else None


def _sniff_obj(head: bytes) -> str | None:
    """OBJ: an ASCII head with a ``v``, ``f``, ``o`` or ``g`` line."""
    try:
        sample = head.decode("ascii")
    except UnicodeDecodeError:
        sample = ""
    if any(line.split()[:1] in (["v"], ["f"], ["o"], ["g"]) for line in sample.splitlines()):
        return "obj"
    return None


def load_triangles(
    source: str | Path | bytes,
    file_type: str | None = None,
    *,
    allow_external: bool = False,
) -> NDArray[np.float64]:
    """Read a mesh and return its triangles.

    Args:
        source: a path, or the file's bytes.
        file_type: one of :data:`SUPPORTED_TYPES`; by default the path's extension,
            else sniffed from the bytes.
        allow_external: for a path, let the loader open files beside it (a glTF's
            ``.bin``); bytes never reach another file.

    Returns:
        (n, 3, 3) float64: vertex ``j`` of triangle ``i`` is ``[i, j]``, in mesh units.
        Degenerate triangles are kept (they voxelize as segments or points).

    Raises:
        MeshError: unreadable, unsupported or not a triangle mesh, no triangles, or
            non-finite coordinates.
    """
    import trimesh

    data, path = _read_source(source)
    resolver: Any = _NoFiles()
    if path is not None and allow_external:
        resolver = trimesh.resolvers.FilePathResolver(str(path.parent))
    kind = (file_type or detect_type(data, path.name if path else None)).lower()
    if kind not in SUPPORTED_TYPES:
        raise MeshError(f"unsupported mesh type {kind!r}; supported: {', '.join(SUPPORTED_TYPES)}")
    if not data.strip():
        raise MeshError("the mesh file is empty")

    check_declared_sizes(data, kind)
    triangles = _triangles_of(_parse(data, kind, resolver))
    if triangles.shape[0] == 0:
        raise MeshError(f"the {kind.upper()} file holds no triangles")
    if not np.all(np.isfinite(triangles)):
        raise MeshError("the mesh has vertices with non-finite (NaN or infinite) coordinates")
    return triangles


def _read_source(source: str | Path | bytes) -> tuple[bytes, Path | None]:
    """The bytes of a mesh given as bytes or a path, and the path (``None`` for bytes)."""
    if isinstance(source, bytes):
        return source, None
    path = Path(source)
    try:
        return path.read_bytes(), path
    except OSError as exc:
        raise MeshError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None


def _parse(data: bytes, kind: str, resolver: Any) -> Any:
    """trimesh's mesh of ``data`` (of type ``kind``); its failures as :class:`MeshError`."""
    import trimesh

    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        return trimesh.load(
            io.BytesIO(data), file_type=kind, resolver=resolver, force="mesh", process=False
        )
    except MeshError:
        raise
    except (ImportError, MemoryError, RecursionError) as exc:  # not the input's fault
        raise reader_failure(exc, kind) from None
    except Exception as exc:  # trimesh raises anything from its parsers
        raise MeshError(f"cannot parse the {kind.upper()} mesh: {exc}") from None


def _triangles_of(loaded: Any) -> NDArray[np.float64]:
    if isinstance(loaded, Mapping) or not hasattr(loaded, "faces"):
        return np.zeros((0, 3, 3), dtype=np.float64)
    faces = np.asarray(loaded.faces)
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    if faces.size == 0 or vertices.size == 0:
        return np.zeros((0, 3, 3), dtype=np.float64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError("the mesh faces are not triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError("the mesh faces refer to vertices that do not exist")
    triangles: NDArray[np.float64] = vertices[faces]
    return triangles
