"""The ``.svdag`` file, versions 1 and 2: encode, decode and validate (``docs/format.md``).

A file is ``magic | u64 H | JSON header (H bytes, space padded to H % 8 == 0) |
payload (W little-endian u32 words)``. The payload stores the DAG level by level,
root first; an interior node is a child-mask word followed by one word index per
present child, a leaf is a 64-bit 4x4x4 mask in two words (low word first).
Version 2 adds sections after the payload (:mod:`svdag.sections`): the subtree voxel
counts and the colour stream.

In memory a DAG is a :class:`DagNodes` (:mod:`svdag.nodes`): per interior level the
child masks and the child indices (into the next level, in increasing child index),
and the leaf masks. Everything here is numpy-vectorized; nothing loops over nodes in
Python.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import sections
from svdag._checks import int_field, is_int, need
from svdag.colors import ColorStream
from svdag.exceptions import FormatError
from svdag.nodes import DagNodes, InteriorLevel, popcount8, popcount64
from svdag.voxel_order import subtree_counts

__all__ = [
    "LEAF_KIND",
    "MAGIC",
    "MIN_VOXEL_ULPS",
    "VERSION",
    "VERSIONS",
    "DagNodes",
    "InteriorLevel",
    "LevelInfo",
    "SvdagFile",
    "check_counts",
    "checked_stream",
    "decode",
    "decode_head",
    "decode_mapped",
    "encode",
    "grid_problem",
    "is_minimal",
    "payload_crc_problem",
    "payload_view",
    "popcount8",
    "popcount64",
    "read_header",
    "read_sections",
    "to_nodes",
    "to_payload",
]

MAGIC = b"SVDAG\r\n\x1a"
VERSION = 1
"""The version of a file without colours (the v1 layout, byte for byte)."""
VERSIONS = (1, 2)
"""The versions this reader reads."""
LEAF_KIND = "4x4x4"


@dataclass(frozen=True)
class LevelInfo:
    """A level's entry in the header: ``nodes`` at payload words ``offset .. offset+words-1``."""

    nodes: int
    offset: int
    words: int


@dataclass
class SvdagFile:
    """A decoded file: its header object, its payload words and its version 2 sections.

    Attributes:
        header: the JSON header.
        words: (W,) uint32, the payload.
        levels: the header's ``levels``.
        colors: the SVCC colour stream (version 2 with a ``"colors"`` section), or None.
        counts: the subtree voxel counts of every node, ``D - 1`` (n_L,) arrays, root
            first, leaves last (the leaves' from their masks, uint64; the others as
            stored: uint64, or for :func:`decode_mapped` little-endian views of the
            section, 4 or 8 bytes wide), or None without a ``"counts"`` section.
            :func:`to_nodes` checks them against the DAG.
    """

    header: dict[str, Any]
    words: NDArray[np.uint32]
    levels: list[LevelInfo] = field(default_factory=list)
    colors: bytes | None = None
    counts: list[NDArray[np.unsignedinteger[Any]]] | None = None
    _stream: ColorStream | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def depth(self) -> int:
        return int(self.header["depth"])

    @property
    def version(self) -> int:
        return int(self.header["version"])

    def color_stream(self) -> ColorStream | None:
        """The colour stream, parsed and checked once (None without colours).

        Raises:
            FormatError: the stream is not valid SVCC, or disagrees with the header.
        """
        if self._stream is None and self.colors is not None:
            self._stream = checked_stream(self.colors, self.header)
        return self._stream


# ----------------------------------------------------------------------------- encode


_PAYLOAD_SLICE = 1 << 22  # nodes per slice of to_payload (bounds its temporaries)


def _node_starts(offset: int, counts: NDArray[np.uint8]) -> NDArray[np.uint32]:
    """Word index of each node of an interior level: node ``j`` starts after ``j`` masks
    and the child pointers of the nodes before it. (n,) uint32."""
    starts = np.empty(counts.shape[0], dtype=np.uint32)
    carry = offset
    for a in range(0, counts.shape[0], _PAYLOAD_SLICE):
        part = counts[a : a + _PAYLOAD_SLICE]
        before = np.cumsum(part, dtype=np.int64) - part
        starts[a : a + part.shape[0]] = carry + np.arange(part.shape[0]) + before
        carry += part.shape[0] + int(before[-1]) + int(part[-1])
    return starts


def to_payload(dag: DagNodes) -> tuple[NDArray[np.uint32], list[LevelInfo]]:
    """Lay out ``dag`` as payload words.

    Level by level and in slices of nodes, so that the temporaries stay small beside
    the payload (two levels' node positions, uint32, and one slice's).

    Returns:
        words: (W,) uint32, the payload.
        levels: one :class:`LevelInfo` per level, root first.

    Raises:
        OverflowError: the payload has more than 2^32 words (version 1 cannot address
            them).
    """
    level_words = dag.level_words()
    offsets = [0, *np.cumsum(level_words).tolist()]
    total = int(offsets[-1])
    if total > 1 << 32:
        raise OverflowError("payload exceeds 2^32 words; version 1 cannot address it")
    words = np.zeros(total, dtype=np.uint32)
    infos = [
        LevelInfo(nodes=n, offset=int(offsets[i]), words=w)
        for i, (n, w) in enumerate(zip(dag.level_nodes(), level_words, strict=True))
    ]
    leaf_base = int(offsets[len(dag.interior)])

    def starts_of(i: int) -> NDArray[np.uint32]:
        if i == len(dag.interior):  # leaves: two words each
            leaf_starts = np.arange(dag.leaves.shape[0], dtype=np.uint32) * np.uint32(2)
            leaf_starts += np.uint32(leaf_base)
            return leaf_starts
        return _node_starts(offsets[i], popcount8(dag.interior[i].masks))

    starts = starts_of(0) if dag.interior else np.zeros(0, np.uint32)
    for i, lvl in enumerate(dag.interior):
        below = starts_of(i + 1)
        level = words[offsets[i] : offsets[i + 1]]
        for a in range(0, lvl.nodes, _PAYLOAD_SLICE):
            b = min(a + _PAYLOAD_SLICE, lvl.nodes)
            local = starts[a:b].astype(np.int64) - offsets[i]
            lo = int(local[0])
            hi = int(starts[b]) - offsets[i] if b < lvl.nodes else level.shape[0]
            seg = level[lo:hi]
            is_mask = np.zeros(hi - lo, dtype=bool)
            is_mask[local - lo] = True
            seg[is_mask] = lvl.masks[a:b]
            # The other words are the child pointers, in node order, each node's in
            # child order: node j's first child is pointer number start_j - j.
            seg[~is_mask] = below[lvl.children[lo - a : hi - b]]
        starts = below
    leaf_words = dag.leaves.astype("<u8").view("<u4")
    words[leaf_base : leaf_base + leaf_words.shape[0]] = leaf_words
    return words, infos


def encode(
    dag: DagNodes,
    *,
    voxels: int,
    origin: tuple[float, float, float],
    voxel_size: float,
    extra: Mapping[str, Any] | None = None,
    colors: bytes | None = None,
) -> bytes:
    """The bytes of a ``.svdag`` file of ``dag``.

    Args:
        dag: the minimal DAG, nodes in the order they are to be stored.
        voxels: number of set voxels.
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of one voxel, in mesh units.
        extra: more header keys (``"stats"``, ``"builder"``, ...); must be JSON-able and
            deterministic for byte-identical rebuilds.
        colors: the SVCC colour stream of the voxels (:func:`svdag.colors.encode`, one
            colour per set voxel in depth-first order): the file is version 2, with the
            subtree counts and the stream after the payload. None: version 1.

    Raises:
        ValueError: the grid cannot be resolved in float64, an ``extra`` key is reserved
            or NaN, or ``colors`` is not an SVCC stream of ``voxels`` colours.
        OverflowError: the payload has more than 2^32 words.
    """
    problem = grid_problem(origin, voxel_size, dag.depth)
    if problem is not None:
        raise ValueError(problem)
    words, infos = to_payload(dag)
    n_words = int(words.shape[0])
    # A deep DAG's payload is gigabytes: it is copied once, into the file's bytes.
    payload = np.ascontiguousarray(words, dtype="<u4").data.cast("B")
    del words
    header: dict[str, Any] = {
        "format": "svdag",
        "version": VERSION,
        "depth": dag.depth,
        "leaf": LEAF_KIND,
        "levels": [{"nodes": i.nodes, "offset": i.offset, "words": i.words} for i in infos],
        "payload_words": n_words,
        "payload_crc32": zlib.crc32(payload),
        "voxels": int(voxels),
        "grid": {"origin": [float(c) for c in origin], "voxel_size": float(voxel_size)},
    }
    tail = b""
    if colors is not None:
        keys, tail = sections.write(subtree_counts(dag), colors, int(voxels), len(payload))
        header.update(keys, version=2)
    for key, value in (extra or {}).items():
        if key in header or key in sections.KEYS:
            raise ValueError(f"header key {key!r} is reserved")
        header[key] = value
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return b"".join((MAGIC, struct.pack("<Q", len(text)), text, payload, tail))


#: A voxel must span at least this many float64 steps (ulps) of the grid's largest
#: coordinate, or voxel centres and faces cannot be told apart in mesh coordinates.
MIN_VOXEL_ULPS = 64


def grid_problem(origin: tuple[float, float, float], voxel_size: float, depth: int) -> str | None:
    """Why a grid cannot be used in float64 mesh coordinates, or None when it can.

    Args:
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of one voxel, in mesh units.
        depth: the grid is ``2**depth`` voxels a side.
    """
    far = max(abs(float(c)) for c in origin) + float(voxel_size) * 2.0**depth
    if not math.isfinite(far):
        return f"the grid reaches beyond float64 (origin {list(origin)}, side 2^{depth} voxels)"
    if voxel_size < MIN_VOXEL_ULPS * math.ulp(far):
        return (
            f"grid voxel_size {voxel_size:g} is too small for coordinates near {far:g}: "
            f"float64 resolves only {math.ulp(far):g} there; move the origin closer to 0 "
            "or use larger voxels"
        )
    return None


# ----------------------------------------------------------------------------- decode


def _reject_constant(name: str) -> Any:
    raise FormatError(f"header is not valid JSON: {name} is not a JSON number")


def _finite(value: Any) -> bool:
    """True for a JSON number (not a bool) that is a finite float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def read_header(data: bytes | bytearray | memoryview) -> tuple[dict[str, Any], int]:
    """Parse magic, header length and JSON header.

    Returns:
        header: the JSON object.
        payload_offset: byte offset of the payload (``16 + H``).
    """
    buf = memoryview(data)
    need(len(buf) >= 16, f"file is {len(buf)} bytes, shorter than the 16-byte preamble")
    need(bytes(buf[:8]) == MAGIC, "not a .svdag file (bad magic)")
    (hlen,) = struct.unpack("<Q", buf[8:16])
    need(hlen % 8 == 0, f"header length {hlen} is not a multiple of 8")
    need(16 + hlen <= len(buf), f"header length {hlen} runs past the end of the file")
    try:
        text = bytes(buf[16 : 16 + hlen]).decode("utf-8")
        header = json.loads(text, parse_constant=_reject_constant)
    except FormatError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        # ValueError: JSONDecodeError, or an integer of too many digits
        raise FormatError(f"header is not UTF-8 JSON: {exc}") from None
    need(isinstance(header, dict), "header is not a JSON object")
    return header, 16 + int(hlen)


def _check_version(header: dict[str, Any], versions: Collection[int]) -> int:
    need(header.get("format") == "svdag", "header 'format' is not 'svdag'")
    version = header.get("version")
    known = ", ".join(str(v) for v in sorted(versions))
    need(
        is_int(version) and version in versions,
        f"unsupported version {version!r} (this reader knows {known})",
    )
    return int(version)  # type: ignore[arg-type]


def _check_header(header: dict[str, Any]) -> tuple[int, list[LevelInfo], int]:
    depth = int_field(header, "depth", "header")
    need(2 <= depth <= 30, f"depth {depth} out of range (2..30)")
    need(header.get("leaf") == LEAF_KIND, f"leaf kind {header.get('leaf')!r} is not '4x4x4'")
    levels_raw = header.get("levels")
    need(isinstance(levels_raw, list), "header 'levels' must be a list")
    assert isinstance(levels_raw, list)
    need(len(levels_raw) == depth - 1, f"{len(levels_raw)} levels for depth {depth}")
    levels: list[LevelInfo] = []
    expect_offset = 0
    for i, lv in enumerate(levels_raw):
        need(isinstance(lv, dict), f"level {i} is not an object")
        info = LevelInfo(
            nodes=int_field(lv, "nodes", f"level {i}"),
            offset=int_field(lv, "offset", f"level {i}"),
            words=int_field(lv, "words", f"level {i}"),
        )
        need(info.nodes >= 0 and info.words >= 0, f"level {i}: negative count")
        need(info.offset == expect_offset, f"level {i}: offset {info.offset} != {expect_offset}")
        expect_offset += info.words
        levels.append(info)
    words = int_field(header, "payload_words", "header")
    need(words == expect_offset, f"payload_words {words} != sum of level words {expect_offset}")
    need(int_field(header, "voxels", "header") >= 0, "voxels is negative")
    int_field(header, "payload_crc32", "header")
    grid = header.get("grid")
    need(isinstance(grid, dict), "header 'grid' must be an object")
    assert isinstance(grid, dict)
    origin = grid.get("origin")
    need(
        isinstance(origin, list) and len(origin) == 3 and all(_finite(c) for c in origin),
        "grid origin must be three finite numbers",
    )
    size = grid.get("voxel_size")
    need(
        isinstance(size, int | float) and _finite(size) and size > 0,
        "grid voxel_size must be a positive finite number",
    )
    assert isinstance(origin, list)
    assert isinstance(size, int | float)
    problem = grid_problem((origin[0], origin[1], origin[2]), size, depth)
    need(problem is None, str(problem))
    return depth, levels, words


def decode(
    data: bytes | bytearray | memoryview,
    *,
    check_crc: bool = True,
    versions: Collection[int] = VERSIONS,
) -> SvdagFile:
    """Parse a file's bytes; checks magic, header, crcs and the version 2 sections'
    placement, not the node structure (:func:`to_nodes`).

    Args:
        data: the file.
        check_crc: check the payload's (and sections') CRC-32.
        versions: the versions to accept; ``(1,)`` reads as a version 1 reader does.
    """
    f = decode_mapped(data, versions=versions)
    if check_crc:
        problem = payload_crc_problem(payload_view(memoryview(data), f.header), f.header)
        need(problem is None, str(problem))
    read_sections(f, data, check_crc=check_crc)
    return f


def decode_mapped(
    data: bytes | bytearray | memoryview, *, versions: Collection[int] = VERSIONS
) -> SvdagFile:
    """Checks 1-16 of :func:`decode`: the file with its payload words as a view of
    ``data`` (a mapped file's stays mapped), and no sections yet.

    The caller runs check 17 (:func:`payload_crc_problem`, e.g. in a thread beside the
    structure checks) and then :func:`read_sections`, and reports a failed check 17
    before any later check's failure.
    """
    header, start = read_header(data)
    version = _check_version(header, versions)
    _depth, levels, nwords = _check_header(header)
    size = len(memoryview(data)) - start
    need(
        size == 4 * nwords or (version == 2 and size > 4 * nwords),
        f"payload is {size} bytes, header says {4 * nwords}",
    )
    payload = memoryview(data)[start : start + 4 * nwords]
    words = np.frombuffer(payload, dtype="<u4").astype(np.uint32, copy=False)
    return SvdagFile(header=header, words=words, levels=levels)


def decode_head(
    head: bytes, file_size: int, *, versions: Collection[int] = VERSIONS
) -> tuple[dict[str, Any], list[LevelInfo], int]:
    """Checks 1-16 of a file of ``file_size`` bytes from its first bytes alone (a remote
    file): ``head`` holds at least the preamble and the header, or the whole file.

    Returns:
        the header, its levels and the payload's byte offset (``16 + H``).
    """
    need(file_size >= 16, f"file is {file_size} bytes, shorter than the 16-byte preamble")
    need(len(head) >= 16, "the first bytes of the file do not hold its preamble")
    (hlen,) = struct.unpack("<Q", head[8:16])
    need(
        bytes(head[:8]) != MAGIC or hlen % 8 != 0 or 16 + hlen <= file_size,
        f"header length {hlen} runs past the end of the file",
    )
    header, start = read_header(head)
    version = _check_version(header, versions)
    _depth, levels, nwords = _check_header(header)
    size = file_size - start
    need(
        size == 4 * nwords or (version == 2 and size > 4 * nwords),
        f"payload is {size} bytes, header says {4 * nwords}",
    )
    return header, levels, start


def read_sections(
    f: SvdagFile,
    data: bytes | bytearray | memoryview,
    *,
    check_crc: bool = True,
    copy_counts: bool = True,
) -> None:
    """Checks 2.1-2.12 of a version 2 file (nothing for version 1): sets ``f.colors``
    and ``f.counts`` (``copy_counts=False``: the stored counts stay views of ``data``).
    """
    if f.version != 2:
        return
    buf = memoryview(data)
    end = 16 + int.from_bytes(bytes(buf[8:16]), "little") + 4 * f.words.shape[0]
    nodes = [lv.nodes for lv in f.levels]
    found = sections.read(f.header, buf, end, nodes, check_crc=check_crc, copy_counts=copy_counts)
    f.colors = found.colors
    if found.counts is not None:
        f.counts = [*found.counts, _leaf_counts(f.words, f.levels[-1])]


def payload_view(data: memoryview, header: Mapping[str, Any]) -> memoryview:
    """The payload bytes of a file whose header passed :func:`decode`'s checks."""
    start = 16 + int.from_bytes(bytes(data[8:16]), "little")
    return data[start : start + 4 * int(header["payload_words"])]


_CRC_SLICE = 1 << 26  # bytes per zlib.crc32 call (each releases the GIL)


def payload_crc_problem(payload: memoryview, header: Mapping[str, Any]) -> str | None:
    """Check 17's message when the payload's CRC-32 is not the header's, else None.

    Computed in slices of 64 MiB, so that a mapped payload is read once, in order.
    """
    crc = 0
    for a in range(0, len(payload), _CRC_SLICE):
        crc = zlib.crc32(payload[a : a + _CRC_SLICE], crc)
    if crc == header["payload_crc32"]:
        return None
    return f"payload crc32 {crc:#010x} does not match header"


def _leaf_counts(words: NDArray[np.uint32], info: LevelInfo) -> NDArray[np.uint64]:
    """(nodes,) uint64: the popcount of each leaf of the leaf level (two words a leaf)."""
    pairs = words[info.offset : info.offset + 2 * min(info.nodes, info.words // 2)]
    counts: NDArray[np.uint64] = popcount64(pairs.view("<u8")).astype(np.uint64)
    return counts


PLAIN_ENCODING = "svdag"
"""The header's ``encoding`` of the payload layout of docs/format.md (also: no key)."""


def require_plain(header: Mapping[str, Any]) -> None:
    """Raise :class:`FormatError` for a payload in another encoding than the plain layout,
    which every reader of node words here assumes (an SSVDAG file's payload is read by
    :func:`svdag.ssvdag.decode_ssvdag` only)."""
    encoding = header.get("encoding", PLAIN_ENCODING)
    need(
        encoding == PLAIN_ENCODING,
        f"header 'encoding' {encoding!r} is not the plain layout this reader reads",
    )


def to_nodes(f: SvdagFile) -> DagNodes:
    """Validate the payload's node structure and return it as :class:`DagNodes`.

    Checks: masks use bits 0-7 only and are non-zero (but an empty root); every
    pointer is the start of a node of the next level; the pointed-to nodes tile
    their level exactly, from its first word to its last (so every node is reachable
    and every word is a node's); node counts match the header; the voxel count
    matches the header. Version 2: the stored subtree counts are the DAG's, and the
    colour stream is valid SVCC of one colour a voxel.
    """
    require_plain(f.header)
    dag = _structure(f)
    if f.counts is not None:
        check_counts(f.counts, subtree_counts(dag))
    f.color_stream()
    return dag


def _structure(f: SvdagFile) -> DagNodes:
    levels = f.levels
    need(levels[0].nodes == 1, f"level 0 holds {levels[0].nodes} nodes, not 1 (the root)")
    interior: list[InteriorLevel] = []
    # Word indices (absolute) of the nodes of the current level, in storage order.
    starts = np.zeros(1, dtype=np.int64)
    for li in range(f.depth - 2):
        masks = _level_masks(f.words, starts, levels[li], li)
        if li == 0 and masks[0] == 0:
            empty = DagNodes(f.depth, _empty_levels(levels, masks), np.zeros(0, np.uint64))
            return _voxels_checked(empty, f.header)
        need(bool(np.all(masks != 0)), f"level {li}: a node below the root has no children")
        children, starts = _child_pointers(f.words, starts, levels[li], levels[li + 1], li)
        interior.append(InteriorLevel(masks=masks, children=children))
    leaves = _leaves(f.words, starts, levels[-1], f.depth)
    return _voxels_checked(DagNodes(depth=f.depth, interior=interior, leaves=leaves), f.header)


def check_counts(
    stored: list[NDArray[np.unsignedinteger[Any]]], truth: list[NDArray[np.uint64]]
) -> None:
    """Checks 2.13 and S19: the stored subtree counts of each level equal ``truth``, those
    recomputed from the (stored) nodes, level by level."""
    for level, (mine, real) in enumerate(zip(stored, truth, strict=True)):
        need(mine.shape == real.shape, f"counts: level {level} holds {mine.size} counts")
        bad = np.flatnonzero(mine != real)
        if bad.size:
            i = int(bad[0])
            raise FormatError(
                f"counts: level {level} node {i} holds {int(mine[i])} voxels, its subtree "
                f"holds {int(real[i])}"
            )


def checked_stream(colors: bytes, header: Mapping[str, Any]) -> ColorStream:
    """Checks 2.14-2.15: the parsed colour stream, once it agrees with the header's
    voxels and max_error."""
    stream = ColorStream.parse(colors)
    voxels = header["voxels"]
    need(
        stream.count == voxels,
        f"colors: the stream holds {stream.count} colours, the file {voxels} voxels",
    )
    claimed = header[sections.COLORS]["max_error"]
    need(
        stream.max_error == claimed,
        f"colors: the stream's max_error {stream.max_error} != the header's {claimed}",
    )
    return stream


def _level_masks(
    words: NDArray[np.uint32], starts: NDArray[np.int64], info: LevelInfo, li: int
) -> NDArray[np.uint8]:
    """(n,) the child masks of an interior level's nodes, which start at the (n,) word
    indices ``starts``; checks that the nodes tile the level's words exactly."""
    end = info.offset + info.words
    need(
        info.words > 0 and int(starts[-1]) < end,
        f"level {li}: its {info.words} words cannot hold its nodes",
    )
    need(
        int(starts[0]) == info.offset,
        f"level {li}: its first word {info.offset} is not a node (no pointer reaches it)",
    )
    masks_w = words[starts]
    need(not np.any(masks_w >> 8), f"level {li}: a child mask uses bits 8-31")
    masks = masks_w.astype(np.uint8)
    sizes = 1 + popcount8(masks).astype(np.int64)
    need(
        bool(np.all(starts[1:] == starts[:-1] + sizes[:-1])) and starts[-1] + sizes[-1] == end,
        f"level {li}: nodes do not tile words {info.offset}..{end - 1}",
    )
    return masks


def _empty_levels(levels: list[LevelInfo], root_mask: NDArray[np.uint8]) -> list[InteriorLevel]:
    """The interior levels of an empty grid: the empty root, then empty levels."""
    need(
        all(lv.nodes == 0 and lv.words == 0 for lv in levels[1:]),
        "empty root but deeper levels are not empty",
    )
    root = InteriorLevel(masks=root_mask, children=np.zeros(0, np.uint32))
    below = [
        InteriorLevel(masks=np.zeros(0, np.uint8), children=np.zeros(0, np.uint32))
        for _ in range(len(levels) - 2)  # the interior levels but the root
    ]
    return [root, *below]


def _child_pointers(
    words: NDArray[np.uint32],
    starts: NDArray[np.int64],
    info: LevelInfo,
    nxt: LevelInfo,
    li: int,
) -> tuple[NDArray[np.uint32], NDArray[np.int64]]:
    """The child pointers of an interior level whose nodes tile it from ``starts``.

    Returns:
        children: (pointers,) uint32, each pointer as a node index in the next level.
        child_starts: (m,) int64, word indices of the next level's nodes, in order:
            the words its pointers reach, ``m`` the header's node count of that level.
    """
    # The nodes tile the level: its pointers are the words that are not masks, in
    # storage order (node by node, each node's children in order).
    is_ptr = np.ones(info.words, dtype=bool)
    is_ptr[starts - info.offset] = False
    # Relative to the next level (uint32: a pointer below it wraps past its end).
    rel = words[info.offset : info.offset + info.words][is_ptr] - np.uint32(nxt.offset)
    del is_ptr
    need(bool(np.all(rel < nxt.words)), f"level {li}: a child pointer leaves level {li + 1}")
    # The pointed-to words, in order, are the next level's node starts.
    pointed = np.zeros(nxt.words, dtype=bool)
    pointed[rel] = True
    child_starts = np.flatnonzero(pointed) + nxt.offset
    need(
        len(child_starts) == nxt.nodes,
        f"level {li + 1}: {len(child_starts)} nodes are pointed to, header says {nxt.nodes}",
    )
    node_of_word = np.cumsum(pointed, dtype=np.uint32)
    del pointed
    node_of_word -= np.uint32(1)
    return node_of_word[rel], child_starts


def _leaves(
    words: NDArray[np.uint32], starts: NDArray[np.int64], info: LevelInfo, depth: int
) -> NDArray[np.uint64]:
    """(m,) uint64 leaf masks of the leaf level, whose leaves the last interior level's
    pointers reach at the word indices ``starts`` (the root at word 0 for depth 2)."""
    if depth == 2:
        need(info.words == 2, "depth 2: the root leaf must be 2 words")
    need(info.words == 2 * info.nodes, "leaf level words != 2 x nodes")
    expect = info.offset + 2 * np.arange(info.nodes, dtype=np.int64)
    need(
        len(starts) == info.nodes and bool(np.all(starts == expect)),
        "leaf pointers do not land on leaf starts",
    )
    lw = words[info.offset : info.offset + info.words].astype(np.uint64)
    leaves = lw[0::2] | (lw[1::2] << np.uint64(32))
    if depth > 2 or info.nodes != 1 or leaves[0] != 0:
        need(bool(np.all(leaves != 0)) or depth == 2, "a leaf below the root is empty")
    return leaves


def _voxels_checked(dag: DagNodes, header: Mapping[str, Any]) -> DagNodes:
    """``dag``, once its voxel count is the header's."""
    voxels = dag.voxel_count()
    claimed = header["voxels"]
    need(voxels == claimed, f"the DAG holds {voxels} voxels, the header says {claimed}")
    return dag


def is_minimal(dag: DagNodes) -> bool:
    """True when no two nodes of one level are equal (same mask and children, or leaf).

    Nodes are compared by a 64-bit hash first (a sort of 8 bytes a node) and in full
    only where hashes meet, so that a level of 10^8 nodes is checked in seconds.
    """
    leaves = np.sort(dag.leaves)
    if np.any(leaves[1:] == leaves[:-1]):
        return False
    del leaves
    for lvl in dag.interior:
        if lvl.nodes < 2:
            continue
        first = lvl.first_child()
        hashes = _node_hashes(lvl, first)
        ordered = np.sort(hashes)  # (cheaper than the argsort, needed only where hashes meet)
        if not np.any(ordered[1:] == ordered[:-1]):
            continue
        del ordered
        order = np.argsort(hashes, kind="stable")
        hashes = hashes[order]
        meet = np.flatnonzero(hashes[1:] == hashes[:-1])
        for i in meet.tolist():  # rare: equal nodes, or a hash collision
            a, b = int(order[i]), int(order[i + 1])
            if lvl.masks[a] == lvl.masks[b] and np.array_equal(
                lvl.children[first[a] : first[a + 1]], lvl.children[first[b] : first[b + 1]]
            ):
                return False
    return True


def _node_hashes(lvl: InteriorLevel, first: NDArray[np.int64]) -> NDArray[np.uint64]:
    """A 64-bit hash of each node of a level: of its mask and its children in order.

    (n,) uint64: a mixed mask plus the sum of one mixed term per child (child index and
    rank), so equal nodes hash equal; every node but an empty root has a child.
    """
    with np.errstate(over="ignore"):
        counts = np.diff(first)
        owner_first = np.repeat(first[:-1], counts)
        rank = (np.arange(lvl.children.shape[0], dtype=np.int64) - owner_first).astype(np.uint64)
        term = lvl.children.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        term ^= (rank + np.uint64(1)) * np.uint64(0xBF58476D1CE4E5B9)
        term ^= term >> np.uint64(31)
        term *= np.uint64(0x94D049BB133111EB)
        h = lvl.masks.astype(np.uint64) * np.uint64(0xD6E8FEB86659FD93)
        has = counts > 0
        if lvl.children.shape[0]:
            h[has] += np.add.reduceat(term, first[:-1][has])
        h ^= h >> np.uint64(29)
    return h
