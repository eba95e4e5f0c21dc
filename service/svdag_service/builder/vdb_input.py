"""Reading an uploaded ``.vdb`` file: its active voxels are the set voxels.

The file is read by OpenVDB's own Python module in a process of its own
(``_vdb_read_helper.py``, run by the Python that imports the module, as for the VDB
export: :func:`svdag.export.find_openvdb_python`), under an address-space limit and a
time limit, so a hostile file costs that process, not this one. The helper counts the
active voxels and measures their box before it writes any coordinate.

The chosen grid is the one named ``density``, else the file's first. Its transform must
be a uniform scale and a translation; VDB index ``(i, j, k)`` is a voxel's centre, so
svdag's voxel ``(i, j, k) - shift`` is the box of side ``s`` around it, where ``shift``
is 0 along an axis whose indices are all >= 0, else the smallest index (svdag's voxels
start at 0): a grid exported by ``svdag export --to vdb`` comes back voxel for voxel.

May import: numpy, :mod:`svdag.export` and :mod:`svdag_service.builder.mesh_errors`.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from svdag.export import MissingDependency, find_openvdb_python
from svdag_service.builder.mesh_errors import MeshError, MeshReaderMissing, MeshTooLarge

__all__ = ["VdbGrid", "inspect_vdb", "read_vdb"]

HELPER = Path(__file__).with_name("_vdb_read_helper.py")
_MESSAGE_CHARS = 2000


@dataclass(frozen=True)
class VdbGrid:
    """What a ``.vdb`` upload holds.

    Attributes:
        name: the chosen grid's name.
        voxels: active voxels (declared by the file's metadata for :func:`inspect_vdb`).
        shift: (3,) int64, the index that becomes svdag's voxel 0.
        side: voxels a side of the box from ``shift`` to the largest active index.
        voxel_size: mesh units (0 for :func:`inspect_vdb`: the transform is not read).
        origin: the svdag grid's minimum corner, mesh units (zeros for :func:`inspect_vdb`).
        ijk: (n, 3) int64 svdag voxel coordinates (:func:`read_vdb` only).
    """

    name: str
    voxels: int
    shift: tuple[int, int, int]
    side: int
    voxel_size: float = 0.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ijk: NDArray[np.int64] | None = None


def _python() -> str:
    try:
        return find_openvdb_python()
    except MissingDependency as exc:
        raise MeshReaderMissing(f".vdb uploads cannot be read here: {exc}") from None


def _run(args: list[str], memory_bytes: int, seconds: float, out: IO[bytes]) -> None:
    """Run the helper with ``args``, its stdout into ``out``; raise on a crash or timeout."""

    with tempfile.TemporaryFile() as errors:
        try:
            proc = subprocess.run(
                [_python(), "-I", str(HELPER), str(memory_bytes), *args],
                stdout=out,
                stderr=errors,
                stdin=subprocess.DEVNULL,
                timeout=seconds,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise MeshTooLarge(f"the VDB file takes longer than {seconds:g} s to read") from None
        if proc.returncode != 0:
            errors.seek(0)
            tail = errors.read().decode(errors="replace").strip()[-_MESSAGE_CHARS:]
            if "MemoryError" in tail or "bad_alloc" in tail or proc.returncode < 0:
                raise MeshTooLarge(
                    "the VDB file needs more memory to read than is allowed "
                    f"({memory_bytes // 2**20} MiB)"
                )
            raise MeshError(f"OpenVDB cannot read the file: {tail or 'no message'}")


def _answer(line: bytes) -> dict[str, Any]:
    """The helper's JSON line, its refusal raised."""
    try:
        answer: dict[str, Any] = json.loads(line)
    except ValueError:
        raise MeshError("OpenVDB's reader gave no answer for the file") from None
    if answer.get("error") == "too_large":
        raise MeshTooLarge(str(answer["message"]))
    if "error" in answer:
        raise MeshError(str(answer["message"]))
    return answer


def _shift_and_side(
    low: list[int], high: list[int], voxels: int
) -> tuple[tuple[int, int, int], int]:
    if voxels == 0:
        return (0, 0, 0), 1
    shift = tuple(min(int(a), 0) for a in low)
    side = max(int(h) - s + 1 for h, s in zip(high, shift, strict=True))
    return (shift[0], shift[1], shift[2]), side


def inspect_vdb(path: Path, memory_bytes: int, seconds: float) -> VdbGrid:
    """The chosen grid's name, declared voxel count and box, from the metadata alone."""
    with tempfile.TemporaryFile() as out:
        _run(["inspect", str(path)], memory_bytes, seconds, out)
        out.seek(0)
        answer = _answer(out.readline())
    voxels = int(answer["voxels"])
    shift, side = _shift_and_side(answer["bbox_min"], answer["bbox_max"], voxels)
    return VdbGrid(str(answer["name"]), voxels, shift, side)


def read_vdb(
    path: Path, *, max_voxels: int, max_side: int, memory_bytes: int, seconds: float
) -> VdbGrid:
    """The chosen grid's active voxels and placement.

    Raises:
        MeshTooLarge: more than ``max_voxels`` active voxels, a box above ``max_side``, or
            the reader ran out of ``memory_bytes`` or ``seconds``.
        MeshError: not a VDB file OpenVDB reads, no grids, or an unsupported transform.
        MeshReaderMissing: no Python here imports OpenVDB's module.
    """
    args = ["read", str(path), str(max_voxels), str(max_side)]
    with tempfile.TemporaryFile() as out:
        _run(args, memory_bytes, seconds, out)
        out.seek(0)
        answer = _answer(out.readline())
        raw = out.read(12 * int(answer["voxels"]) + 1)
    voxels = int(answer["voxels"])
    if len(raw) != 12 * voxels:
        raise MeshError(f"OpenVDB's reader gave {len(raw) // 12} of the {voxels} active voxels")
    shift, side = _shift_and_side(answer["bbox_min"], answer["bbox_max"], voxels)
    index = np.frombuffer(raw, dtype="<i4").reshape(-1, 3).astype(np.int64)
    size = float(answer["voxel_size"])
    origin = np.asarray(answer["translation"], dtype=np.float64) + size * (np.asarray(shift) - 0.5)
    return VdbGrid(
        name=str(answer["name"]),
        voxels=voxels,
        shift=shift,
        side=side,
        voxel_size=size,
        origin=(float(origin[0]), float(origin[1]), float(origin[2])),
        ijk=index - np.asarray(shift, dtype=np.int64),
    )
