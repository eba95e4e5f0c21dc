"""Loading triangle meshes: OBJ, PLY, STL, OFF, GLB, glTF and a ``.zip`` of an OBJ with
its MTL and textures, through trimesh.

Everything is read from the given bytes (or the given file) alone: when
``allow_external`` is false no other file is ever opened (an OBJ's ``mtllib``, a
glTF's external ``uri``), which is what the service needs for uploads; a ``.zip`` is
read in memory and its OBJ sees only the archive's files
(:mod:`~svdag_service.builder.archive`). Scenes are flattened with their transforms
applied. :func:`load_triangles` gives a plain array of triangles; :func:`load_mesh` with
``colors=True`` also each triangle's colour data (:mod:`~svdag_service.builder.materials`).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from svdag_service.builder.materials import MeshColors, TextureBudget
from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.builder.mesh_limits import (
    MeshLimits,
    check_declared_sizes,
    configured_limits,
    reader_failure,
)

if TYPE_CHECKING:
    from svdag_service.builder.archive import Archive

__all__ = [
    "GRID_FILE_TYPES",
    "SUPPORTED_TYPES",
    "UPLOAD_TYPES",
    "LoadedMesh",
    "MeshError",
    "MeshTooLarge",
    "detect_type",
    "load_mesh",
    "load_triangles",
]

SUPPORTED_TYPES = ("obj", "ply", "stl", "off", "glb", "gltf", "zip")
"""Mesh types (``zip``: an OBJ with its MTL and images, or an ooc_svo_builder octree)."""
GRID_FILE_TYPES = ("binvox", "vdb")
"""Voxel grid files (:mod:`~svdag_service.builder.grid_inputs`); a ``.zip`` may be one too."""
UPLOAD_TYPES = SUPPORTED_TYPES + GRID_FILE_TYPES
_VDB_MAGIC = b" BDV\0\0\0\0"


@dataclass
class LoadedMesh:
    """A loaded mesh.

    Attributes:
        triangles: (n, 3, 3) float64, vertex ``j`` of triangle ``i`` at ``[i, j]``, mesh units.
        colors: each triangle's colour data (``load_mesh(colors=True)`` only).
        warnings: what the build should tell (an archive's missing files, colours).
    """

    triangles: NDArray[np.float64]
    colors: MeshColors | None = None
    warnings: list[str] = field(default_factory=list)


class _FolderResolver:
    """trimesh's resolver of the files beside a mesh, which also tries an MTL texture
    statement's last word (``map_Kd -clamp on wood.png``), as the archive's does."""

    def __init__(self, folder: Path) -> None:
        import trimesh

        self._files = trimesh.resolvers.FilePathResolver(str(folder))

    def get(self, name: str) -> bytes:
        try:
            data: bytes = self._files.get(name)
        except Exception:
            words = name.split()
            if len(words) < 2:
                raise
            data = self._files.get(words[-1])
        return data

    def namespaced(self, namespace: str) -> Any:
        return self._files.namespaced(namespace)

    def write(self, name: str, data: Any) -> None:
        raise MeshError("writing files is not allowed")

    def keys(self) -> list[str]:
        return list(self._files.keys())  # type: ignore[no-untyped-call]

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._files

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)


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
    """The type of ``data`` (one of :data:`UPLOAD_TYPES`): from the file name's extension,
    else sniffed from the bytes. A ``zip`` may hold an octree, told by its entries
    (:func:`~svdag_service.builder.grid_inputs.zip_holds_octree`).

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
            + ", ".join("." + t for t in UPLOAD_TYPES)
        )
    return sniffed


def _type_of_name(filename: str) -> str | None:
    """The type a file name's extension names; ``None`` without an extension."""
    suffix = Path(filename).suffix.lower().lstrip(".")
    if not suffix:
        return None
    if suffix in ("octree", "octreenodes", "octreedata"):
        raise MeshError(
            f"{filename!r} is one file of an ooc_svo_builder octree: upload its .octree, "
            ".octreenodes (and .octreedata) together in one .zip"
        )
    if suffix not in UPLOAD_TYPES:
        raise MeshError(
            f"unsupported mesh type {suffix!r} (from {filename!r}); "
            f"supported: {', '.join(UPLOAD_TYPES)}"
        )
    return suffix


def _sniff_header(data: bytes, head: bytes) -> str | None:
    """GLB, binvox, VDB, zip, PLY, OFF or glTF by the first bytes (``head``: the first 512
    of ``data``)."""
    if head[:4] == b"glTF":
        return "glb"
    if head[:7] == b"#binvox":
        return "binvox"
    if head[:8] == _VDB_MAGIC:
        return "vdb"
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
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
    return load_mesh(source, file_type, allow_external=allow_external).triangles


def load_mesh(
    source: str | Path | bytes,
    file_type: str | None = None,
    *,
    allow_external: bool = False,
    colors: bool = False,
    limits: MeshLimits | None = None,
) -> LoadedMesh:
    """Read a mesh: its triangles (as :func:`load_triangles`) and, with ``colors``, each
    triangle's colour data.

    Args:
        source, file_type, allow_external: as for :func:`load_triangles`; a ``.zip``
            holds one OBJ, its MTL files and textures (only its own files are read).
        colors: also read the materials, textures, UVs and vertex colours.
        limits: the size limits (default: the settings').

    Raises:
        MeshTooLarge: over the limits (triangles, the archive's sizes, texture pixels).
        MeshError: as for :func:`load_triangles`; a bad archive; a texture that does
            not decode.
    """
    data, path = _read_source(source)
    kind = (file_type or detect_type(data, path.name if path else None)).lower()
    if kind not in SUPPORTED_TYPES:
        raise MeshError(f"unsupported mesh type {kind!r}; supported: {', '.join(SUPPORTED_TYPES)}")
    if not data.strip():
        raise MeshError("the mesh file is empty")
    warnings: list[str] = []
    resolver: Any = _NoFiles()
    if kind == "zip":  # without colours, the OBJ alone: its MTL and images are not read
        archive = _unzipped(data)
        data, kind = archive.obj, "obj"
        if colors:
            resolver = archive.resolver()
            warnings.extend(archive.warnings)
    elif path is not None and allow_external:
        resolver = _FolderResolver(path.parent) if colors else _files_beside(path)
    limits = limits or configured_limits()
    check_declared_sizes(data, kind, limits)
    if colors:
        triangles, mesh_colors = _colored_triangles(data, kind, resolver, limits)
        warnings.extend(mesh_colors.warnings)
    else:
        triangles, mesh_colors = _triangles_of(_parse(data, kind, resolver, "mesh")), None
    if triangles.shape[0] == 0:
        raise MeshError(f"the {kind.upper()} file holds no triangles")
    if not np.all(np.isfinite(triangles)):
        raise MeshError("the mesh has vertices with non-finite (NaN or infinite) coordinates")
    return LoadedMesh(triangles, mesh_colors, warnings)


def _unzipped(data: bytes) -> Archive:
    """The files of a ``.zip`` upload, read within the settings' limits."""
    from svdag_service.builder.archive import ArchiveLimits, read_archive
    from svdag_service.settings import Settings

    return read_archive(data, ArchiveLimits.from_settings(Settings()))


def _files_beside(path: Path) -> Any:
    import trimesh

    return trimesh.resolvers.FilePathResolver(str(path.parent))


def _colored_triangles(
    data: bytes, kind: str, resolver: Any, limits: MeshLimits
) -> tuple[NDArray[np.float64], MeshColors]:
    """The triangles of a mesh file and their colour data: the same triangles, in the same
    order, as :func:`load_triangles` reads (the instances of the scene, each transformed
    as trimesh's ``Scene.to_mesh`` does), with the visuals each came with."""
    from svdag_service.builder.material_sources import read_sources
    from svdag_service.builder.mesh_colors import ColorCollector

    budget = TextureBudget(limits)
    sources = read_sources(data, kind, resolver, budget)
    scene = _parse(sources.data, kind, resolver, "scene")
    collector = ColorCollector(kind, sources, budget)
    pieces: list[NDArray[np.float64]] = []
    for geometry, vertices, faces in _instances(scene):
        pieces.append(_checked_triangles(vertices, faces))
        collector.add(geometry, faces)
    if not pieces:
        return np.zeros((0, 3, 3), dtype=np.float64), collector.finish()
    return np.concatenate(pieces), collector.finish()


def _instances(scene: Any) -> Iterator[tuple[Any, NDArray[np.float64], NDArray[np.int64]]]:
    """Each triangle mesh instance of a trimesh scene: ``(geometry, vertices, faces)``,
    vertices moved by the instance's transform exactly as ``Scene.dump`` moves them (and
    faces reversed where the transform flips their winding)."""
    import trimesh

    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if not isinstance(geometry, trimesh.Trimesh):
            continue
        moved = trimesh.Trimesh(
            vertices=np.array(geometry.vertices, dtype=np.float64),
            faces=np.array(geometry.faces),
            process=False,
            validate=False,
        )
        moved.apply_transform(transform)
        vertices = np.asarray(moved.vertices, dtype=np.float64)
        faces = np.asarray(moved.faces, dtype=np.int64)
        if faces.size == 0 or vertices.size == 0:
            continue
        yield geometry, vertices, faces.reshape(-1, faces.shape[-1])


def _read_source(source: str | Path | bytes) -> tuple[bytes, Path | None]:
    """The bytes of a mesh given as bytes or a path, and the path (``None`` for bytes)."""
    if isinstance(source, bytes):
        return source, None
    path = Path(source)
    try:
        return path.read_bytes(), path
    except OSError as exc:
        raise MeshError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None


def _parse(data: bytes, kind: str, resolver: Any, force: str) -> Any:
    """trimesh's mesh (``force="mesh"``) or scene (``"scene"``) of ``data`` (of type
    ``kind``); its failures as :class:`MeshError`."""
    import trimesh

    logging.getLogger("trimesh").setLevel(logging.ERROR)
    try:
        return trimesh.load(
            io.BytesIO(data), file_type=kind, resolver=resolver, force=force, process=False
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
    return _checked_triangles(vertices, faces)


def _checked_triangles(vertices: NDArray[np.float64], faces: NDArray[Any]) -> NDArray[np.float64]:
    """``vertices[faces]`` (k, 3, 3), the faces checked to be triangles of those vertices."""
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError("the mesh faces are not triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError("the mesh faces refer to vertices that do not exist")
    triangles: NDArray[np.float64] = vertices[faces]
    return triangles
