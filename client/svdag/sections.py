"""The sections of a version 2 ``.svdag`` file: write them, find them, check them.

A version 2 file is a version 1 file (preamble, header, payload) followed by
*sections*, named in the header's ``"sections"`` list (``docs/format.md``, version 2).
The section area starts at the first multiple of 8 at or after the payload's end
(0 or 4 zero bytes after it); each section's ``offset`` is counted in bytes from the
area's start and is a multiple of 8. The sections follow one another in the list's
order, each at the first multiple of 8 at or after the end of the one before (zero
bytes between), and the file ends where the last one ends.

Known sections, each described by the header key of its name:

- ``"counts"``: the subtree voxel count of every interior node, level by level, root
  first (a leaf's count is its popcount, not stored); a level's counts are
  ``widths[L]`` = 4 or 8 bytes each (4 when its largest count is below ``2^32``),
  little-endian, and the level is zero-padded to a multiple of 8 bytes.
- ``"colors"``: the SVCC colour stream (:mod:`svdag.colors`), one colour per set voxel
  in depth-first order.

May import: numpy, :mod:`svdag._checks`, :mod:`svdag.exceptions`.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag._checks import int_field, is_int, need

__all__ = [
    "ALIGN",
    "CODEC",
    "COLORS",
    "COUNTS",
    "KEYS",
    "SPACE",
    "Section",
    "SectionData",
    "read",
    "write",
]

ALIGN = 8
COUNTS = "counts"
COLORS = "colors"
KEYS = ("sections", COUNTS, COLORS)
"""The header keys of version 2 (reserved in every version)."""
CODEC = "svcc1"
SPACE = "srgb8"
_KNOWN = (COUNTS, COLORS)
_STREAM_MAGIC = b"SVCC"
_STREAM_VERSION = 1
_WIDE = 1 << 32


def _align(n: int) -> int:
    return n + (-n % ALIGN)


@dataclass(frozen=True)
class Section:
    """A ``"sections"`` entry: ``length`` bytes at ``offset`` of the section area."""

    name: str
    offset: int
    length: int
    crc32: int

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "offset": self.offset,
            "length": self.length,
            "crc32": self.crc32,
        }


@dataclass(frozen=True)
class SectionData:
    """What a version 2 file's sections hold.

    Attributes:
        counts: per interior level, root first, (nodes,) subtree voxel counts (uint64,
            or views of the section as stored); None without a ``"counts"`` section.
        colors: the SVCC colour stream; None without a ``"colors"`` section.
    """

    counts: list[NDArray[np.unsignedinteger[Any]]] | None
    colors: bytes | None


# ----------------------------------------------------------------------------- write


def count_width(counts: NDArray[np.unsignedinteger[Any]]) -> int:
    """Bytes a count of a level with these counts is stored in: 4, or 8 from ``2^32``."""
    return 8 if counts.size and int(counts.max()) >= _WIDE else 4


def pack_counts(counts: list[NDArray[np.uint64]], widths: list[int]) -> bytes:
    """The ``"counts"`` section of the interior levels' counts, stored ``widths`` wide."""
    parts = []
    for level, width in zip(counts, widths, strict=True):
        raw = level.astype("<u4" if width == 4 else "<u8").tobytes()
        parts.append(raw + bytes(-len(raw) % ALIGN))
    return b"".join(parts)


def stream_header(stream: bytes) -> tuple[int, int]:
    """``(voxels, max_error)`` from an SVCC stream's first 16 bytes.

    Raises:
        ValueError: the bytes do not start like an SVCC version 1 stream.
    """
    head = bytes(stream[:16])
    if len(head) < 16 or head[:4] != _STREAM_MAGIC or head[4] != _STREAM_VERSION:
        raise ValueError("colors is not an SVCC version 1 colour stream (svdag.colors.encode)")
    return int.from_bytes(head[8:16], "little"), head[6]


def write(
    counts: list[NDArray[np.uint64]], stream: bytes, voxels: int, payload_bytes: int
) -> tuple[dict[str, Any], bytes]:
    """The version 2 header keys and the bytes that follow the payload.

    Args:
        counts: :func:`svdag.voxel_order.subtree_counts` of the DAG (leaves last).
        stream: its SVCC colour stream.
        voxels: the DAG's set voxels.
        payload_bytes: ``4 W``.

    Returns:
        keys: ``"sections"``, ``"counts"`` and ``"colors"``, in that order.
        tail: the padding after the payload, then the sections.

    Raises:
        ValueError: the stream is not SVCC or does not hold ``voxels`` colours.
    """
    count, error = stream_header(stream)
    if count != voxels:
        raise ValueError(f"the colour stream holds {count} colours, the DAG {voxels} voxels")
    interior = counts[:-1]
    widths = [count_width(c) for c in interior]
    entries: list[dict[str, Any]] = []
    parts: list[bytes] = [bytes(-payload_bytes % ALIGN)]
    at = 0
    for name, body in ((COUNTS, pack_counts(interior, widths)), (COLORS, stream)):
        parts.append(bytes(_align(at) - at))
        at = _align(at)
        entries.append(Section(name, at, len(body), zlib.crc32(body)).as_json())
        parts.append(body)
        at += len(body)
    meta = {"codec": CODEC, "max_error": error, "space": SPACE, "count": count}
    keys = {"sections": entries, COUNTS: {"widths": widths}, COLORS: meta}
    return keys, b"".join(parts)


# ----------------------------------------------------------------------------- read


def read(
    header: dict[str, Any],
    data: memoryview,
    payload_end: int,
    level_nodes: list[int],
    *,
    check_crc: bool = True,
    copy_counts: bool = True,
) -> SectionData:
    """Find, check and read the sections of a version 2 file.

    Args:
        header: the header, whose version 1 keys are checked.
        data: the whole file.
        payload_end: the byte after the payload's last word (``16 + H + 4 W``).
        level_nodes: the header's node count of each level, root first.
        check_crc: check the sections' CRC-32s.
        copy_counts: the counts as uint64 copies; False: read-only little-endian views
            of ``data``, 4 or 8 bytes wide as stored (for a mapped file).

    Raises:
        FormatError: the sections, their header keys or their bytes are not valid.
    """
    sections = _entries(header)
    names = [s.name for s in sections]
    widths = _widths(header, len(level_nodes) - 1) if COUNTS in names else None
    _colors_meta(header, COLORS in names)
    need(COLORS not in names or COUNTS in names, "section 'colors' needs a 'counts' section")
    _place(sections, data, payload_end)
    start = _align(payload_end)
    blobs = {s.name: data[start + s.offset : start + s.offset + s.length] for s in sections}
    if widths is not None:
        need_bytes = sum(_align(n * w) for n, w in zip(level_nodes, widths, strict=False))
        got = len(blobs[COUNTS])
        need(got == need_bytes, f"counts: section is {got} bytes, its levels need {need_bytes}")
    if check_crc:
        for s in sections:
            crc = zlib.crc32(blobs[s.name])
            need(crc == s.crc32, f"section {s.name!r} crc32 {crc:#010x} does not match header")
    counts = (
        None if widths is None else _unpack_counts(blobs[COUNTS], level_nodes, widths, copy_counts)
    )
    return SectionData(counts, bytes(blobs[COLORS]) if COLORS in blobs else None)


def _entries(header: dict[str, Any]) -> list[Section]:
    """The ``"sections"`` list, each entry well-formed, no name twice."""
    raw = header.get("sections")
    need(isinstance(raw, list), "header 'sections' must be a list")
    assert isinstance(raw, list)
    out: list[Section] = []
    for i, entry in enumerate(raw):
        need(isinstance(entry, dict), f"section {i} is not an object")
        name = entry.get("name")
        need(isinstance(name, str), f"section {i}: 'name' must be a string")
        section = Section(
            name=str(name),
            offset=int_field(entry, "offset", f"section {i}"),
            length=int_field(entry, "length", f"section {i}"),
            crc32=int_field(entry, "crc32", f"section {i}"),
        )
        need(section.offset >= 0 and section.length >= 0, f"section {i}: negative offset or length")
        need(all(s.name != name for s in out), f"section {name!r} is named twice")
        out.append(section)
    for key in _KNOWN:
        need(
            key not in header or key in [s.name for s in out],
            f"header {key!r} but no {key!r} section",
        )
    return out


def _widths(header: dict[str, Any], interior: int) -> list[int]:
    """The ``"counts"`` object's ``widths``: ``interior`` entries, each 4 or 8."""
    meta = header.get(COUNTS)
    need(
        isinstance(meta, dict) and isinstance(meta.get("widths"), list),
        "header 'counts' must be an object with a list 'widths'",
    )
    assert isinstance(meta, dict)
    widths = meta["widths"]
    need(len(widths) == interior, f"counts: {len(widths)} widths for {interior} interior levels")
    for level, width in enumerate(widths):
        need(
            is_int(width) and width in (4, 8),
            f"counts: level {level} width {width!r} is not 4 or 8",
        )
    return [int(w) for w in widths]


def _colors_meta(header: dict[str, Any], present: bool) -> None:
    """Check the ``"colors"`` object (when the file has a ``"colors"`` section)."""
    if not present:
        return
    meta = header.get(COLORS)
    need(isinstance(meta, dict), "header 'colors' must be an object")
    assert isinstance(meta, dict)
    codec, space = meta.get("codec"), meta.get("space")
    need(codec == CODEC, f"colors: unknown codec {codec!r} (this reader knows {CODEC!r})")
    need(space == SPACE, f"colors: unknown colour space {space!r} (this reader knows {SPACE!r})")
    error = int_field(meta, "max_error", "colors")
    need(0 <= error <= 255, f"colors: max_error {error} is not 0..255")
    count = int_field(meta, "count", "colors")
    voxels = header["voxels"]
    need(count == voxels, f"colors: count {count} != voxels {voxels}")


def _place(sections: list[Section], data: memoryview, payload_end: int) -> None:
    """Each section aligned, inside the file, after the one before without overlap or
    gap, zero padding between, and nothing after the last."""
    start = _align(payload_end) if sections else payload_end
    size = len(data) - start
    need(size >= 0, f"the file ends {-size} bytes before its section area")
    need(not any(data[payload_end:start]), "nonzero padding after the payload")
    end = 0
    previous = "the payload"
    for s in sections:
        need(s.offset % ALIGN == 0, f"section {s.name!r}: offset {s.offset} is not a multiple of 8")
        need(
            s.offset + s.length <= size,
            f"section {s.name!r} (bytes {s.offset}..{s.offset + s.length} of the section area) "
            f"runs past the end of the file ({size} bytes after the payload)",
        )
        need(s.offset >= end, f"section {s.name!r} overlaps {previous}")
        need(s.offset == _align(end), f"section {s.name!r} at {s.offset} leaves a gap after {end}")
        need(
            not any(data[start + end : start + s.offset]),
            f"nonzero padding before section {s.name!r}",
        )
        end, previous = s.offset + s.length, f"section {s.name!r}"
    need(size == end, f"the file has {size - end} bytes after its last section")


def _unpack_counts(
    blob: memoryview, level_nodes: list[int], widths: list[int], copy: bool
) -> list[NDArray[np.unsignedinteger[Any]]]:
    """The interior levels' counts from the ``"counts"`` section (whose length is checked):
    each level's padding zero, its width the narrowest that holds its largest count."""
    out: list[NDArray[np.unsignedinteger[Any]]] = []
    at = 0
    for level, (nodes, width) in enumerate(zip(level_nodes, widths, strict=False)):
        raw = np.frombuffer(blob, "<u4" if width == 4 else "<u8", count=nodes, offset=at)
        at += nodes * width
        need(not any(blob[at : _align(at)]), f"counts: nonzero padding after level {level}")
        at = _align(at)
        counts = raw.astype(np.uint64) if copy else raw
        need(
            count_width(counts) == width,
            f"counts: level {level} is {width} bytes wide, its largest count needs 4",
        )
        out.append(counts)
    return out
