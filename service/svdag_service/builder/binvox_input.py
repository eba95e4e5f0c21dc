"""Reading an uploaded ``.binvox`` voxel grid (Patrick Min's format) within limits.

Layout (as :mod:`svdag.export.binvox` writes it): an ASCII header::

    #binvox 1
    dim NX NY NZ
    translate tx ty tz
    scale S
    data

then ``(value, count)`` byte pairs, ``count`` 1..255, that run over the ``NX NY NZ``
voxels in binvox's order, ``index = x NZ NY + z NY + y`` (y fastest, then z, then x).
``translate`` is the grid's minimum corner and ``scale`` the side of its cube (the
largest of the three dimensions), in mesh units: voxel ``(i, j, k)`` is the box from
``translate + (i, j, k) S / N`` to ``translate + (i + 1, j + 1, k + 1) S / N``.

The header's dimensions and the runs' total are checked, and the set voxels counted,
before any voxel coordinate is made, so memory is bounded by the file and the limit
on set voxels, never by the dense grid.

May import: numpy and :mod:`svdag_service.builder.mesh_errors`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from svdag_service.builder.mesh_errors import MeshError, MeshTooLarge

__all__ = ["BinvoxHeader", "parse_header", "read_voxels"]

HEADER_BYTES = 1024
"""The longest header accepted (the header ``binvox`` writes is under 100 bytes)."""
MAGIC = b"#binvox"


@dataclass(frozen=True)
class BinvoxHeader:
    """A ``.binvox`` header.

    Attributes:
        dims: (NX, NY, NZ) voxels along x, y and z.
        translate: the grid's minimum corner, mesh units.
        scale: the side of the grid's cube, mesh units.
        data_offset: where the run-length pairs start in the file, bytes.
    """

    dims: tuple[int, int, int]
    translate: tuple[float, float, float]
    scale: float
    data_offset: int

    @property
    def side(self) -> int:
        """The largest dimension, voxels."""
        return max(self.dims)

    @property
    def voxel_size(self) -> float:
        return self.scale / self.side


def parse_header(head: bytes, max_side: int) -> BinvoxHeader:
    """The header at the start of a ``.binvox`` file (``head``: at least its first
    :data:`HEADER_BYTES` bytes, or the whole file).

    Raises:
        MeshTooLarge: a dimension is above ``max_side``.
        MeshError: not a binvox header, or a malformed or missing line.
    """
    end = head.find(b"\ndata\n", 0, HEADER_BYTES)
    if not head.startswith(MAGIC):
        raise MeshError("not a binvox file: it does not start with '#binvox'")
    if end < 0:
        raise MeshError(f"the binvox header has no 'data' line in its first {HEADER_BYTES} bytes")
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise MeshError("the binvox header is not ASCII text") from None
    if lines[0].split()[1:] != ["1"]:
        raise MeshError(f"unsupported binvox version {lines[0]!r} (version 1 is read)")
    fields = {words[0]: words[1:] for line in lines[1:] if (words := line.split())}
    dims = _integers(fields, "dim")
    translate = _numbers(fields, "translate", 3)
    (scale,) = _numbers(fields, "scale", 1)
    if min(dims) < 1:
        raise MeshError(f"the binvox dimensions {list(dims)} are not all positive")
    if max(dims) > max_side:
        raise MeshTooLarge(
            f"the binvox grid is {'x'.join(map(str, dims))} voxels; at most {max_side} a side "
            "are accepted (SVDAG_MAX_DEPTH)"
        )
    if not scale > 0:
        raise MeshError(f"the binvox scale must be positive, not {scale:g}")
    return BinvoxHeader(dims, translate, scale, end + len(b"\ndata\n"))  # type: ignore[arg-type]


def _integers(fields: dict[str, list[str]], key: str) -> tuple[int, int, int]:
    words = fields.get(key)
    if words is None or len(words) != 3 or not all(w.isdigit() for w in words):
        raise MeshError(f"the binvox header needs a line '{key}' with three whole numbers")
    return int(words[0]), int(words[1]), int(words[2])


def _numbers(fields: dict[str, list[str]], key: str, count: int) -> tuple[float, ...]:
    words = fields.get(key)
    try:
        values = tuple(float(w) for w in words or ())
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise MeshError(f"the binvox header needs a line '{key}' with {count} finite numbers")
    return values


def read_voxels(
    data: bytes, max_side: int, max_voxels: int
) -> tuple[BinvoxHeader, NDArray[np.int64]]:
    """The header and the set voxels of a whole ``.binvox`` file.

    Returns:
        The header, and (n, 3) int64 voxel coordinates ``(x, y, z)``, in binvox's order.

    Raises:
        MeshTooLarge: more than ``max_voxels`` set voxels, or a side above ``max_side``.
        MeshError: a malformed header, an odd number of run bytes, a run of length 0 or
            a value other than 0 and 1, or runs that do not cover the grid exactly.
    """
    header = parse_header(data[:HEADER_BYTES], max_side)
    starts, lengths = _set_runs(data, header, max_voxels)
    linear = _expand(starts, lengths)
    _, ny, nz = header.dims
    x, rest = np.divmod(linear, nz * ny)
    z, y = np.divmod(rest, ny)
    return header, np.stack([x, y, z], axis=1)


def _set_runs(
    data: bytes, header: BinvoxHeader, max_voxels: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The first linear index and the length of every run of set voxels, checked."""
    body = np.frombuffer(data, dtype=np.uint8, offset=header.data_offset)
    if body.size % 2:
        raise MeshError("the binvox voxel data has an odd number of bytes (runs are pairs)")
    values, counts = body[0::2], body[1::2].astype(np.int64)
    if body.size and (values.max() > 1 or counts.min() == 0):
        raise MeshError("the binvox voxel data has a run value other than 0 or 1, or of length 0")
    cells = math.prod(header.dims)
    ends = np.cumsum(counts)
    total = int(ends[-1]) if ends.size else 0
    if total != cells:
        dims = "x".join(map(str, header.dims))
        raise MeshError(f"the binvox runs cover {total} voxels; the {dims} grid has {cells}")
    set_runs = values == 1
    voxels = int(counts[set_runs].sum())
    if voxels > max_voxels:
        raise MeshTooLarge(
            f"the binvox grid has {voxels} set voxels; at most {max_voxels} are accepted "
            "(SVDAG_MAX_GRID_VOXELS)"
        )
    lengths = counts[set_runs]
    return ends[set_runs] - lengths, lengths


def _expand(starts: NDArray[np.int64], lengths: NDArray[np.int64]) -> NDArray[np.int64]:
    """Every index of the runs ``[start, start + length)``, in order: (sum(lengths),)."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    first = np.cumsum(lengths) - lengths
    step = np.ones(total, dtype=np.int64)
    step[0] = starts[0]
    step[first[1:]] = starts[1:] - (starts[:-1] + lengths[:-1] - 1)
    linear: NDArray[np.int64] = np.cumsum(step)
    return linear
