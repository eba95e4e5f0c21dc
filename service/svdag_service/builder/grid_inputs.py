"""Voxel grids as build inputs: ``.binvox``, ``.vdb`` and an ooc_svo_builder octree zip.

A grid is already voxels, so its build is no voxelization: its set voxels (a VDB grid's
active voxels) are reduced to the minimal DAG on the host, and the file and statistics
are those of a mesh build (``triangles`` left out). The grid keeps its own voxels, never
resampled: the DAG's voxel size and origin are the grid's (binvox: ``scale / N`` and
``translate``; VDB: the transform's, index ``(i, j, k)`` a voxel's centre; an octree:
unit voxels at 0, as ``svdag reduce`` writes), and the depth is the smallest whose cube
holds the grid (:attr:`GridSummary.depth`), or a larger one asked for, the grid then in
the cube's low corner.

An octree zip holds ``NAME.octree`` and ``NAME.octreenodes`` (and, ignored, the
geometry-only ``NAME.octreedata``); a zip is one when it has an ``.octree`` entry and
no ``.obj`` (:func:`zip_holds_octree`).

Every input is bounded before memory is spent on it: the side (``2^max_depth``), the
set voxels (``max_voxels``), a zip's entries and uncompressed bytes; a ``.vdb`` is read
in a process of its own under a memory and a time limit (:mod:`.vdb_input`).
:func:`inspect_grid` reads headers alone (the upload check of a large file);
:func:`load_grid` reads everything.

May import: numpy, :mod:`svdag`, :mod:`svdag_service.settings` and the builder's modules.
"""

from __future__ import annotations

import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from svdag import format as svdag_format
from svdag.exceptions import FormatError
from svdag_service import BUILDER_VERSION
from svdag_service.builder.archive import entry_names
from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge
from svdag_service.builder.octree import RECORD, OctreeHeader, parse_header
from svdag_service.settings import Settings

if TYPE_CHECKING:
    from svdag_service.builder.pipeline import BuildResult, Progress

__all__ = [
    "GRID_TYPES",
    "GridLimits",
    "GridSummary",
    "LoadedGrid",
    "build_grid",
    "inspect_grid",
    "load_grid",
    "zip_holds_octree",
]

GRID_TYPES = ("binvox", "vdb", "octree")
"""Upload types that are voxel grids (``octree``: the zip of an ooc_svo_builder octree)."""
MIN_GRID_DEPTH = 2
_OCTREE_HEADER_BYTES = 4096


@dataclass(frozen=True)
class GridLimits:
    """What a grid input may hold.

    Attributes:
        max_depth: the grid's side is at most ``2^max_depth`` voxels.
        max_voxels: set voxels.
        max_archive_bytes: an octree zip's uncompressed bytes.
        reader_memory_bytes: address space of the ``.vdb`` reader's process.
        reader_seconds: time the ``.vdb`` reader may take.
    """

    max_depth: int
    max_voxels: int
    max_archive_bytes: int
    reader_memory_bytes: int
    reader_seconds: float

    @classmethod
    def from_settings(cls, settings: Settings, *, checking: bool = False) -> GridLimits:
        """The settings' limits; ``checking``: those of the upload check's process."""
        memory = settings.grid_reader_memory_bytes
        seconds = settings.job_timeout or settings.job_timeout_base
        if checking:
            memory = min(memory, settings.check_upload_memory_bytes)
            seconds = settings.check_upload_seconds
        return cls(
            max_depth=settings.max_depth,
            max_voxels=settings.max_grid_voxels,
            max_archive_bytes=settings.max_archive_bytes,
            reader_memory_bytes=memory,
            reader_seconds=seconds,
        )

    @property
    def max_side(self) -> int:
        return 1 << self.max_depth


@dataclass(frozen=True)
class GridSummary:
    """What a grid's headers say.

    Attributes:
        kind: one of :data:`GRID_TYPES`.
        depth: the smallest depth whose cube holds the grid (at least 2).
        voxels: set voxels, where the headers tell (``None``: not known before reading).
    """

    kind: str
    depth: int
    voxels: int | None


@dataclass(frozen=True)
class LoadedGrid:
    """A grid's set voxels and placement.

    Attributes:
        summary: its kind, depth and voxel count.
        ijk: (n, 3) int64 voxel coordinates, each in ``0 .. 2^depth - 1``.
        origin: the cube's minimum corner, mesh units.
        voxel_size: mesh units.
    """

    summary: GridSummary
    ijk: NDArray[np.int64]
    origin: tuple[float, float, float]
    voxel_size: float


def depth_for(side: int) -> int:
    """The smallest depth (at least 2) with ``2^depth >= side``."""
    return max(MIN_GRID_DEPTH, (max(side, 1) - 1).bit_length())


def zip_holds_octree(path: Path, limits: GridLimits | None = None) -> bool:
    """Whether the zip at ``path`` is an octree (an ``.octree`` entry and no ``.obj``).

    Raises:
        MeshError: not a readable zip, an unsafe entry, or both an octree and an OBJ.
        MeshTooLarge: too many entries.
    """
    names = _zip_names(path)
    suffixes = {PurePosixPath(n).suffix.lower() for n in names}
    if ".octree" in suffixes and ".obj" in suffixes:
        raise MeshError("the zip holds both an octree (.octree) and an OBJ mesh; upload one")
    return ".octree" in suffixes


def _zip_names(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as archive:
            return entry_names(archive)
    except MeshError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, OSError) as exc:
        raise MeshError(f"the upload is not a readable zip archive ({exc})") from None


def inspect_grid(path: Path, kind: str, limits: GridLimits) -> GridSummary:
    """The grid's depth and declared voxels from its headers alone (a few kilobytes read;
    a ``.vdb``'s metadata by OpenVDB)."""
    if kind == "binvox":
        from svdag_service.builder.binvox_input import HEADER_BYTES, parse_header

        with open(path, "rb") as f:
            header = parse_header(f.read(HEADER_BYTES), limits.max_side)
        return GridSummary(kind, depth_for(header.side), None)
    if kind == "vdb":
        from svdag_service.builder.vdb_input import inspect_vdb

        grid = inspect_vdb(path, limits.reader_memory_bytes, limits.reader_seconds)
        _check_counts(kind, grid.voxels, grid.side, limits)
        return GridSummary(kind, depth_for(grid.side), grid.voxels)
    if kind == "octree":
        return GridSummary(kind, _octree_header(path, limits).depth, None)
    raise MeshError(f"{kind!r} is not a voxel grid type; one of {', '.join(GRID_TYPES)}")


def _check_counts(kind: str, voxels: int, side: int, limits: GridLimits) -> None:
    if voxels > limits.max_voxels:
        raise MeshTooLarge(
            f"the {kind} grid has {voxels} set voxels; at most {limits.max_voxels} are "
            "accepted (SVDAG_MAX_GRID_VOXELS)"
        )
    if side > limits.max_side:
        raise MeshTooLarge(
            f"the {kind} grid is {side} voxels a side; at most {limits.max_side} are accepted "
            "(SVDAG_MAX_DEPTH)"
        )


def load_grid(path: Path, kind: str, limits: GridLimits) -> LoadedGrid:
    """Every set voxel of the grid at ``path`` and its placement (module docstring).

    Raises:
        MeshTooLarge: over the limits.
        MeshError: a malformed file; the message says what is wrong.
        MeshReaderMissing: a ``.vdb`` without OpenVDB's module on this machine.
    """
    if kind == "binvox":
        return _load_binvox(path, limits)
    if kind == "vdb":
        return _load_vdb(path, limits)
    if kind == "octree":
        return _load_octree(path, limits)
    raise MeshError(f"{kind!r} is not a voxel grid type; one of {', '.join(GRID_TYPES)}")


def _load_binvox(path: Path, limits: GridLimits) -> LoadedGrid:
    from svdag_service.builder.binvox_input import read_voxels

    header, ijk = read_voxels(path.read_bytes(), limits.max_side, limits.max_voxels)
    summary = GridSummary("binvox", depth_for(header.side), int(ijk.shape[0]))
    return LoadedGrid(summary, ijk, header.translate, header.voxel_size)


def _load_vdb(path: Path, limits: GridLimits) -> LoadedGrid:
    from svdag_service.builder.vdb_input import read_vdb

    grid = read_vdb(
        path,
        max_voxels=limits.max_voxels,
        max_side=limits.max_side,
        memory_bytes=limits.reader_memory_bytes,
        seconds=limits.reader_seconds,
    )
    assert grid.ijk is not None
    if grid.voxels and not grid.voxel_size > 0:
        raise MeshError(f"the VDB grid's voxel size is {grid.voxel_size:g}")
    size = grid.voxel_size if grid.voxel_size > 0 else 1.0
    summary = GridSummary("vdb", depth_for(grid.side), grid.voxels)
    return LoadedGrid(summary, grid.ijk, grid.origin, size)


def _octree_entries(names: list[str]) -> tuple[str, str]:
    """The ``.octree`` and ``.octreenodes`` entries of an octree zip's files."""
    headers = [n for n in names if n.lower().endswith(".octree")]
    if len(headers) != 1:
        raise MeshError(f"an octree zip holds one .octree header, not {len(headers)}")
    nodes = str(PurePosixPath(headers[0]).with_suffix(".octreenodes"))
    if nodes not in names:
        raise MeshError(f"the octree zip has {headers[0]!r} but not {nodes!r}")
    return headers[0], nodes


def _octree_header(path: Path, limits: GridLimits) -> OctreeHeader:
    """The header of the octree zip at ``path``, its declared sizes checked (only the
    header entry is decompressed)."""
    try:
        with zipfile.ZipFile(path) as archive:
            head, nodes = _octree_entries(entry_names(archive))
            infos = {_normal(info.filename): info for info in archive.infolist()}
            info = infos[head]
            if info.file_size > _OCTREE_HEADER_BYTES:
                raise MeshError(f"the octree header {head!r} is over {_OCTREE_HEADER_BYTES} bytes")
            with archive.open(info) as stream:
                text = stream.read(_OCTREE_HEADER_BYTES + 1)
            declared = infos[nodes].file_size
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, KeyError) as exc:
        raise MeshError(f"the octree zip cannot be read ({exc})") from None
    header = _parsed_octree_header(text, head)
    _check_octree_sizes(header, declared, nodes, limits)
    return header


def _normal(name: str) -> str:
    """An entry's name as :func:`~.archive.entry_names` writes it."""
    return "/".join(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))


def _parsed_octree_header(text: bytes, name: str) -> OctreeHeader:
    try:
        return parse_header(text.decode("ascii"), name)
    except UnicodeDecodeError:
        raise MeshError(f"the octree header {name!r} is not ASCII text") from None
    except FormatError as exc:
        raise MeshError(str(exc)) from None


def _check_octree_sizes(
    header: OctreeHeader, declared: int, nodes: str, limits: GridLimits
) -> None:
    if header.depth > limits.max_depth:
        raise MeshTooLarge(
            f"the octree is {header.gridlength} voxels a side (depth {header.depth}); at most "
            f"depth {limits.max_depth} is accepted (SVDAG_MAX_DEPTH)"
        )
    need = header.n_nodes * RECORD.itemsize
    if need > limits.max_archive_bytes:
        raise MeshTooLarge(
            f"the octree declares {header.n_nodes} nodes ({need} bytes); at most "
            f"{limits.max_archive_bytes} uncompressed bytes are accepted (SVDAG_MAX_ARCHIVE_BYTES)"
        )
    if declared != need:
        raise MeshError(f"{nodes} is {declared} bytes; {header.n_nodes} nodes need {need}")


def _load_octree(path: Path, limits: GridLimits) -> LoadedGrid:
    from svdag_service.builder.archive import ArchiveLimits, read_files
    from svdag_service.builder.octree import octree_voxels

    header = _octree_header(path, limits)
    files = read_files(path.read_bytes(), ArchiveLimits(max_total_bytes=limits.max_archive_bytes))
    _, nodes = _octree_entries(list(files))
    try:
        ijk = octree_voxels(header, files.pop(nodes), nodes)
    except FormatError as exc:
        raise MeshError(str(exc)) from None
    _check_counts("octree", int(ijk.shape[0]), header.gridlength, limits)
    summary = GridSummary("octree", header.depth, int(ijk.shape[0]))
    return LoadedGrid(summary, ijk, (0.0, 0.0, 0.0), 1.0)


def build_grid(
    source: str | Path | bytes,
    kind: str,
    depth: int | None = None,
    *,
    limits: GridLimits | None = None,
    progress: Progress | None = None,
) -> BuildResult:
    """Build the minimal DAG of a grid file (module docstring).

    Args:
        source: the file's path or bytes.
        kind: one of :data:`GRID_TYPES`.
        depth: the DAG's depth, at least the grid's own; ``None``: the grid's own.
        limits: by default the settings'.
        progress: called with (stage, fraction of the build done).

    Raises:
        MeshError: an unreadable grid, or ``depth`` below the grid's.
        MeshTooLarge: over the limits.
    """
    from svdag_service.builder.pipeline import BuildResult, dag_counts, peak_rss_bytes
    from svdag_service.builder.reduce import dag_from_voxels

    limits = limits or GridLimits.from_settings(Settings())
    start = time.perf_counter()
    grid = _load_source(source, kind, limits)
    depth = _build_depth(grid.summary, depth, limits)
    loaded = time.perf_counter()
    _report(progress, "load", 0.3)
    dag = dag_from_voxels(grid.ijk, depth)
    reduced = time.perf_counter()
    _report(progress, "write", 0.9)
    info = {"origin": list(grid.origin), "voxel_size": grid.voxel_size}
    voxels = int(grid.ijk.shape[0])
    counts = dag_counts(dag, voxels=voxels, triangles=None, grid=info)
    data = svdag_format.encode(
        dag,
        voxels=voxels,
        origin=grid.origin,
        voxel_size=grid.voxel_size,
        extra={"builder": BUILDER_VERSION, "stats": counts, "source": kind},
    )
    done = time.perf_counter()
    _report(progress, "write", 1.0)
    stats = dict(counts)
    stats["timings"] = {
        "load": loaded - start,
        "voxelize": 0.0,
        "reduce": reduced - loaded,
        "write": done - reduced,
        "total": done - start,
    }
    stats["peak_rss_bytes"] = peak_rss_bytes()
    stats["device"] = "host (a voxel grid input: no voxelization)"
    return BuildResult(data=data, stats=stats)


def _report(progress: Progress | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, fraction)


def _load_source(source: str | Path | bytes, kind: str, limits: GridLimits) -> LoadedGrid:
    if not isinstance(source, bytes):
        return load_grid(Path(source), kind, limits)
    with tempfile.NamedTemporaryFile(prefix="svdag-grid-", suffix="." + kind) as f:
        f.write(source)
        f.flush()
        return load_grid(Path(f.name), kind, limits)


def _build_depth(summary: GridSummary, depth: int | None, limits: GridLimits) -> int:
    """The depth a grid is built at: ``depth`` if it holds the grid, else an error."""
    if depth is None:
        return summary.depth
    if depth < summary.depth:
        raise MeshError(
            f"the {summary.kind} grid needs depth {summary.depth} or more "
            f"({1 << summary.depth} voxels a side), not {depth}"
        )
    if depth > limits.max_depth:
        raise MeshTooLarge(f"depth {depth} is above the maximum {limits.max_depth}")
    return depth
