"""Reading sparse voxel octrees written by Baert's ooc_svo_builder.

An SVO is two files: ``NAME.octree``, a text header::

    #octreeheader 1
    gridlength 64
    n_nodes 18555
    n_data 2
    END

and ``NAME.octreenodes``, ``n_nodes`` records of 24 bytes: u64 data index (0 =
none), u64 children base, int8[8] child offsets (-1 = no child, else the child is
record ``base + offset``); child position ``c`` is octant ``x = bit 0, y = bit 1,
z = bit 2``. The root is the last record; the nodes ``log2(gridlength)`` levels
below it are the voxels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from svdag.exceptions import FormatError
from svdag_service.builder import morton

RECORD = np.dtype([("data", "<u8"), ("base", "<u8"), ("offsets", "i1", (8,))])


@dataclass(frozen=True)
class OctreeHeader:
    """The ``.octree`` header: ``gridlength`` voxels a side, ``n_nodes`` records."""

    gridlength: int
    n_nodes: int
    n_data: int

    @property
    def depth(self) -> int:
        return self.gridlength.bit_length() - 1


def read_header(path: Path) -> OctreeHeader:
    """Parse an ``.octree`` header file; raises :class:`FormatError` when malformed."""
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"cannot read octree header {str(path)!r}: {exc}") from None
    return parse_header(text, path.name)


def parse_header(text: str, name: str) -> OctreeHeader:
    """Parse the text of the ``.octree`` header ``name``; :class:`FormatError` when malformed."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines or not lines[0].startswith("#octreeheader"):
        raise FormatError(f"{name}: not an ooc_svo_builder header (no '#octreeheader')")
    if lines[0].split()[1:] != ["1"]:
        raise FormatError(f"{name}: unsupported octree header version {lines[0]!r}")
    fields = _header_fields(name, lines[1:])
    for key in ("gridlength", "n_nodes", "n_data"):
        if key not in fields:
            raise FormatError(f"{name}: header lacks {key!r}")
    grid = fields["gridlength"]
    if grid < 4 or grid & (grid - 1):
        raise FormatError(f"{name}: gridlength {grid} is not a power of two >= 4")
    if fields["n_nodes"] < 1:
        raise FormatError(f"{name}: n_nodes is {fields['n_nodes']}")
    return OctreeHeader(gridlength=grid, n_nodes=fields["n_nodes"], n_data=fields["n_data"])


def _header_fields(name: str, lines: list[str]) -> dict[str, int]:
    """The ``key value`` lines of the header file ``name`` up to ``END``, as numbers."""
    fields: dict[str, int] = {}
    for line in lines:
        if line == "END":
            return fields
        parts = line.split()
        if len(parts) != 2 or not parts[1].isdigit():
            raise FormatError(f"{name}: malformed header line {line!r}")
        fields[parts[0]] = int(parts[1])
    raise FormatError(f"{name}: header has no END line")


def read_octree(path: str | Path) -> tuple[OctreeHeader, NDArray[np.int64]]:
    """The set voxels of an ooc_svo_builder SVO.

    Args:
        path: the ``.octree`` header; ``.octreenodes`` is read from beside it.

    Returns:
        header, and (n, 3) int64 voxel coordinates, sorted by Morton code.

    Raises:
        FormatError: a missing or malformed file, a pointer out of range, a cycle,
            or a tree that is not ``log2(gridlength)`` levels deep.
    """
    path = Path(path)
    header = read_header(path)
    nodes_path = path.with_suffix(".octreenodes")
    try:
        raw = nodes_path.read_bytes()
    except OSError as exc:
        raise FormatError(f"cannot read {nodes_path.name}: {exc.strerror or exc}") from None
    return header, octree_voxels(header, raw, nodes_path.name)


def octree_voxels(header: OctreeHeader, raw: bytes, nodes_name: str) -> NDArray[np.int64]:
    """The set voxels of the node records ``raw`` (the ``.octreenodes`` file ``nodes_name``):
    (n, 3) int64, sorted by Morton code; :class:`FormatError` as for :func:`read_octree`.

    Every record is the child of one node at most, so the walk holds at most ``n_nodes``
    entries whatever the records say (shared children would multiply them level by level).
    """
    if len(raw) != header.n_nodes * RECORD.itemsize:
        raise FormatError(
            f"{nodes_name} is {len(raw)} bytes; {header.n_nodes} nodes need "
            f"{header.n_nodes * RECORD.itemsize}"
        )
    records = np.frombuffer(raw, dtype=RECORD)
    n = header.n_nodes
    base = records["base"].astype(np.int64)
    offsets = records["offsets"].astype(np.int64)
    if records["base"].max(initial=0) >= np.uint64(1 << 62):
        raise FormatError(f"{nodes_name}: a children base is out of range")

    level = np.array([n - 1], dtype=np.int64)
    codes = np.zeros(1, dtype=np.uint64)
    seen = 1
    for _ in range(header.depth):
        offs = offsets[level]
        present = offs >= 0
        if np.any(offs < -1):
            raise FormatError(f"{nodes_name}: a child offset is below -1")
        parent, child = np.nonzero(present)
        seen += parent.size
        if seen > n:
            raise FormatError(f"{nodes_name}: records are the children of more than one node")
        index = base[level[parent]] + offs[parent, child]
        if index.size and (index.min() < 0 or index.max() >= n):
            raise FormatError(f"{nodes_name}: a child index is outside the {n} records")
        if index.size and np.any(index >= level[parent]):
            # ooc_svo_builder writes children before parents; anything else could cycle.
            raise FormatError(f"{nodes_name}: a child record does not precede its parent")
        codes = (codes[parent] << np.uint64(3)) | child.astype(np.uint64)
        level = index
        if level.size == 0:
            break
    if level.size and np.any(offsets[level] >= 0):
        raise FormatError(
            f"{nodes_name}: nodes continue below {header.gridlength}^3 voxels "
            "(the tree is deeper than its gridlength)"
        )
    occupied = records["data"][level] != 0 if level.size else np.zeros(0, dtype=bool)
    codes = np.sort(codes[occupied])
    return morton.decode(codes) if codes.size else np.zeros((0, 3), np.int64)
