"""OpenVDB (``.vdb``): a ``BoolGrid`` of the voxels, and a ``Vec3SGrid`` ``color``; or,
with ``level_set``, a ``FloatGrid`` narrow band level set of their surface.

The voxels' grids are written by svdag itself (:mod:`svdag.export.vdb_file`, OpenVDB's
file format 224), sparsely: every full subtree of 8^3 voxels or more is one tile, every
other non-empty 8^3 block one leaf node made from the DAG's eight 4^3 leaves; no dense
grid is ever made, and OpenVDB is not needed. Their transform puts index ``(i, j, k)``
(a VDB voxel's centre) at the centre of svdag's voxel ``(i, j, k)``: voxel size ``s``,
translation ``origin + s / 2``, so Blender, Houdini and ``vdb_print`` show it at the
mesh's place and scale. With colours, ``color`` holds each voxel's 8-bit sRGB colour
divided by 255 (not linearized), active exactly on the set voxels.

The level set (``export_vdb(..., level_set=True)``, grid ``surface``, class level set):
the exact signed distance in mesh units from each voxel's centre to the boundary of the
set voxels' boxes, negative inside, active where it is under ``half_width`` voxel sizes
(:mod:`svdag.export.levelset`, computed sparsely, block by block), the background
``half_width`` voxel sizes, the inactive values' signs set by OpenVDB's
``signedFloodFill``; the same transform. Colours are not part of it. It is made by
OpenVDB's Python module: Debian's ``python3-openvdb`` is built for Debian's
``/usr/bin/python3`` and numpy, not for this interpreter, so the grid is built in a
child process of the Python that has the module (``_vdb_helper.py``), which reads the
blocks from a pipe. The interpreter is ``$SVDAG_OPENVDB_PYTHON`` when set, else the
first of this Python and ``/usr/bin/python3`` that imports ``pyopenvdb`` (or
``openvdb``).

May import: numpy, :mod:`svdag.dag`, :mod:`svdag.colors` and this package's modules.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from svdag.dag import DAG
from svdag.export._output import (
    ExportError,
    ExportTooLarge,
    MissingDependency,
    Output,
    open_output,
)
from svdag.export.vdb_file import MetaValue, write_vdb

__all__ = [
    "GRID_NAME",
    "LEVEL_SET_NAME",
    "export_vdb",
    "find_openvdb_python",
    "level_set_bytes_estimate",
    "vdb_bytes_estimate",
]

GRID_NAME = "density"
"""The voxels' grid (Blender shows a volume's ``density`` grid by default)."""
LEVEL_SET_NAME = "surface"
"""The level set's grid."""
HALF_WIDTH = 3.0
"""The level set's band: voxels each side of the surface (OpenVDB's default)."""
PYTHON_ENV = "SVDAG_OPENVDB_PYTHON"
HELPER = Path(__file__).with_name("_vdb_helper.py")
_CANDIDATES = (sys.executable, "/usr/bin/python3")
_INSTALL = (
    "the VDB export needs OpenVDB's Python module: install Debian's python3-openvdb "
    f"(apt-get install python3-openvdb), or set {PYTHON_ENV} to a Python that imports "
    "pyopenvdb or openvdb"
)


@functools.cache
def find_openvdb_python() -> str:
    """The Python that imports OpenVDB's module (module docstring).

    Raises:
        MissingDependency: none does; the message says what to install.
    """
    named = os.environ.get(PYTHON_ENV)
    candidates = (named,) if named else _CANDIDATES
    for python in candidates:
        if not python or shutil.which(python) is None:
            continue
        probe = subprocess.run(
            [python, "-I", str(HELPER), "--probe"],
            capture_output=True,
            timeout=120,
            check=False,
        )
        if probe.returncode == 0:
            return python
    tried = ", ".join(c for c in candidates if c)
    raise MissingDependency(f"{_INSTALL} (tried {tried})")


def vdb_bytes_estimate(dag: DAG) -> int:
    """About the size of :func:`export_vdb`'s file: 210 bytes per non-empty 8^3 block
    (a leaf's topology and buffer, 204 bytes, and its share of the nodes above), and
    with colours 130 more per block and 12 per voxel (the tiles of full subtrees make
    it smaller)."""
    levels = dag.nodes.svo_level_nodes()
    blocks = levels[-2] if len(levels) >= 2 else 1
    size = 4096 + 210 * blocks
    if getattr(dag, "has_colors", False):
        size += 12 * dag.voxels + 130 * blocks
    return size


def level_set_bytes_estimate(dag: DAG, half_width: float = HALF_WIDTH) -> int:
    """About the size of a level set export: some 1 KiB per voxel of band width for each
    non-empty 8^3 block (a float leaf is 2 KiB; an estimate)."""
    levels = dag.nodes.svo_level_nodes()
    blocks = levels[-2] if len(levels) >= 2 else 1
    return 4096 + int(1024 * max(half_width, 1.0)) * blocks


def _record(tag: bytes, *parts: NDArray[Any]) -> bytes:
    body = b"".join(np.ascontiguousarray(p).tobytes() for p in parts)
    return tag + struct.pack("<Q", len(body)) + body


def _band_records(dag: DAG, half_width: float) -> Iterator[bytes]:
    """The helper's input of a level set: the band's blocks, the end."""
    from svdag.export.levelset import band_blocks

    size = float(dag.grid.voxel_size)
    background = np.float32(half_width * size)
    for origins, values, band in band_blocks(dag, half_width):
        world = np.where(band, values * np.float32(size), background).astype("<f4")
        head = np.frombuffer(struct.pack("<Q", origins.shape[0]), np.uint8)
        yield _record(b"F", head, origins.astype("<i4"), world)
    yield _record(b"E")


def _header(dag: DAG, name: str, half_width: float) -> bytes:
    grid = dag.grid
    s = float(grid.voxel_size)
    header = {
        "name": name,
        "voxel_size": s,
        "translation": [float(c) + 0.5 * s for c in grid.origin],
        "level_set": half_width,
        "metadata": {
            "svdag_depth": dag.depth,
            "svdag_voxels": dag.voxels,
            "svdag_origin": " ".join(repr(float(c)) for c in grid.origin),
        },
    }
    return json.dumps(header).encode() + b"\n"


@dataclass(frozen=True)
class _Job:
    """What the helper makes: the grid's name and, for a level set, its half-width."""

    name: str
    half_width: float | None = None

    def records(self, dag: DAG) -> Iterator[bytes]:
        assert self.half_width is not None  # only level sets are made by the helper
        return _band_records(dag, self.half_width)


def _run_helper(dag: DAG, path: Path, job: _Job, timeout: float | None) -> dict[str, Any]:
    """Build ``path`` in the helper; its counts."""
    python = find_openvdb_python()
    with tempfile.TemporaryFile() as errors, tempfile.TemporaryFile() as answer:
        proc = subprocess.Popen(
            [python, "-I", str(HELPER), str(path)],
            stdin=subprocess.PIPE,
            stdout=answer,
            stderr=errors,
        )
        try:
            _feed(proc, dag, job)
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise ExportError(f"the VDB export took longer than {timeout} s") from None
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        if proc.returncode != 0:
            raise ExportError(f"the VDB helper failed ({proc.returncode}): {_tail(errors)}")
        answer.seek(0)
        counts: dict[str, Any] = json.loads(answer.read() or b"{}")
        return counts


def _feed(proc: subprocess.Popen[bytes], dag: DAG, job: _Job) -> None:
    pipe: IO[bytes] | None = proc.stdin
    assert pipe is not None
    assert job.half_width is not None
    try:
        pipe.write(_header(dag, job.name, job.half_width))
        for record in job.records(dag):
            pipe.write(record)
    except BrokenPipeError:
        pass  # the helper died: its exit status and stderr say why
    finally:
        with contextlib.suppress(BrokenPipeError):
            pipe.close()


def _tail(f: IO[bytes]) -> str:
    f.seek(0)
    text = f.read().decode(errors="replace").strip()
    return text[-2000:] or "no message"


def _job(name: str | None, limit: int | None, level_set: bool, half_width: float) -> _Job:
    if not level_set:
        return _Job(name or GRID_NAME)
    if not half_width > 0:
        raise ValueError(f"the level set's half-width must be positive, not {half_width!r}")
    return _Job(name or LEVEL_SET_NAME, half_width)


def export_vdb(
    dag: DAG,
    out: Output,
    *,
    name: str | None = None,
    limit: int | None = None,
    timeout: float | None = None,
    level_set: bool = False,
    half_width: float = HALF_WIDTH,
) -> None:
    """Write ``dag`` as an OpenVDB file (module docstring).

    Args:
        dag: the DAG.
        out: a path or a binary file.
        name: the grid's name (default :data:`GRID_NAME`, a level set's
            :data:`LEVEL_SET_NAME`).
        limit: most bytes of the file.
        timeout: seconds the export may take (None: no limit).
        level_set: write a ``FloatGrid`` level set of the voxels' surface instead.
        half_width: the level set's band, voxels each side of the surface (> 0).

    Raises:
        MissingDependency: a level set, and no Python here imports OpenVDB's module.
        ExportError: the export failed or took too long.
        ExportTooLarge: the file is larger than ``limit``.
        ValueError: ``half_width`` is not positive.
    """
    job = _job(name, limit, level_set, half_width)
    if job.half_width is None:
        _write_native(dag, out, job.name, limit, timeout)
        return
    if isinstance(out, str | os.PathLike):
        target = Path(out)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp.vdb")
        try:
            _run_helper(dag, tmp, job, timeout)
            size = tmp.stat().st_size
            if limit is not None and size > limit:
                raise ExportTooLarge(f"the VDB file is {size} bytes, above the limit of {limit}")
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)
        return
    with tempfile.TemporaryDirectory(prefix="svdag-vdb-") as folder:
        path = Path(folder) / "out.vdb"
        _run_helper(dag, path, job, timeout)
        _copy(path, out, limit)


def _metadata(dag: DAG) -> dict[str, MetaValue]:
    return {
        "svdag_depth": dag.depth,
        "svdag_voxels": np.int64(dag.voxels),
        "svdag_origin": " ".join(repr(float(c)) for c in dag.grid.origin),
    }


def _write_native(
    dag: DAG, out: Output, name: str, limit: int | None, timeout: float | None
) -> None:
    """The voxels (and colours) written by :func:`svdag.export.vdb_file.write_vdb`."""
    meta = _metadata(dag)
    if isinstance(out, str | os.PathLike):
        with open_output(out) as sink:
            write_vdb(dag, sink.target, name=name, metadata=meta, limit=limit, timeout=timeout)
        return
    with tempfile.TemporaryFile(prefix="svdag-vdb-") as f:
        write_vdb(dag, f, name=name, metadata=meta, limit=limit, timeout=timeout)
        f.seek(0)
        with open_output(out, limit) as sink:
            while chunk := f.read(1 << 22):
                sink.write(chunk)


def _copy(path: Path, out: Output, limit: int | None) -> None:
    with open_output(out, limit) as sink, open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            sink.write(chunk)
