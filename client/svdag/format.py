"""The ``.svdag`` file, version 1: encode, decode and validate (``docs/format.md``).

A file is ``magic | u64 H | JSON header (H bytes, space padded to H % 8 == 0) |
payload (W little-endian u32 words)``. The payload stores the DAG level by level,
root first; an interior node is a child-mask word followed by one word index per
present child, a leaf is a 64-bit 4x4x4 mask in two words (low word first).

In memory a DAG is a :class:`DagNodes`: per interior level the child masks and
the child indices (into the next level, in increasing child index), and the leaf
masks. Everything here is numpy-vectorized; nothing loops over nodes in Python.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag.exceptions import FormatError

MAGIC = b"SVDAG\r\n\x1a"
VERSION = 1
LEAF_KIND = "4x4x4"

_POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def popcount8(masks: NDArray[np.integer[Any]]) -> NDArray[np.uint8]:
    """Number of set bits of each 8-bit child mask, shape as ``masks``."""
    return _POPCOUNT8[np.asarray(masks, dtype=np.uint8)]


def popcount64(values: NDArray[np.uint64]) -> NDArray[np.int64]:
    """Number of set bits of each 64-bit leaf mask, shape as ``values``."""
    as_bytes = np.ascontiguousarray(values, dtype="<u8").view(np.uint8)
    counts: NDArray[np.int64] = (
        _POPCOUNT8[as_bytes].reshape(*np.shape(values), 8).sum(axis=-1, dtype=np.int64)
    )
    return counts


@dataclass
class InteriorLevel:
    """One level of interior nodes.

    Attributes:
        masks: (n,) uint8, child mask of each node; bit ``c = dx | dy << 1 | dz << 2``.
        children: (sum(popcount(masks)),) uint32, node-major: the index, in the next
            level, of each present child of node 0, then of node 1, ... each node's
            children in increasing child index.
    """

    masks: NDArray[np.uint8]
    children: NDArray[np.uint32]

    @property
    def nodes(self) -> int:
        return int(self.masks.shape[0])

    def first_child(self) -> NDArray[np.int64]:
        """(n + 1,) int64: node ``i``'s children are ``children[first[i]:first[i+1]]``."""
        first = np.zeros(self.nodes + 1, dtype=np.int64)
        np.cumsum(popcount8(self.masks), out=first[1:])
        return first


@dataclass
class DagNodes:
    """A DAG of a ``2^depth`` grid, as arrays.

    Attributes:
        depth: ``D``; the grid is ``2^D`` voxels on a side.
        interior: the ``D - 2`` interior levels, root first (empty for ``D = 2``).
        leaves: (m,) uint64, the 4x4x4 leaf masks; voxel ``(x, y, z)`` of a leaf is
            bit ``x + 4 y + 16 z``.
    """

    depth: int
    interior: list[InteriorLevel]
    leaves: NDArray[np.uint64]
    _totals: _PathTotals | None = field(default=None, init=False, repr=False, compare=False)

    def level_nodes(self) -> list[int]:
        """Node count per level, root first, leaves last."""
        return [lvl.nodes for lvl in self.interior] + [int(self.leaves.shape[0])]

    def level_words(self) -> list[int]:
        """Payload words per level, root first."""
        words = [lvl.nodes + int(lvl.children.shape[0]) for lvl in self.interior]
        return [*words, 2 * int(self.leaves.shape[0])]

    def _path_totals(self) -> _PathTotals:
        """The octree's counts, from one pass down the levels (computed once).

        A node's path count is how many octree nodes it stands for: the root's is 1 and
        a node's is the sum of its parents' over every pointer to it. Only two levels'
        counts (float64, exact below 2^53: any grid up to depth 17 is far below) are
        held at a time, and the pointers are read in slices.
        """
        if self._totals is not None:
            return self._totals
        nodes: list[int] = []
        words = 0.0
        paths = np.ones(1, dtype=np.float64)
        below = [lvl.nodes for lvl in self.interior[1:]] + [int(self.leaves.shape[0])]
        for lvl, n_next in zip(self.interior, below, strict=False):
            counts = popcount8(lvl.masks)
            nodes.append(round(float(paths.sum())))
            words += float(np.dot(paths, 1.0 + counts))
            paths = _spread(paths, counts, lvl.children, n_next)
        nodes.append(round(float(paths.sum())) if paths.size else 0)
        words += 2.0 * float(paths.sum())
        voxels = round(float(np.dot(paths, popcount64(self.leaves)))) if self.leaves.size else 0
        self._totals = _PathTotals(nodes=nodes, words=round(words), voxels=voxels)
        return self._totals

    def voxel_count(self) -> int:
        """Number of set voxels: leaf popcounts weighted by the paths that reach them."""
        return self._path_totals().voxels

    def svo_level_nodes(self) -> list[int]:
        """Node count per level of the octree this DAG reduces (no sharing), root first.

        An empty grid counts its (empty) root, as the file stores it.
        """
        return list(self._path_totals().nodes)

    def svo_bytes(self) -> int:
        """Bytes of that octree in this layout without sharing (docs/format.md, size accounting)."""
        return 4 * self._path_totals().words


@dataclass(frozen=True)
class _PathTotals:
    nodes: list[int]  # octree nodes per level, root first
    words: int  # the octree's payload words without sharing
    voxels: int  # set voxels


_SPREAD_SLICE = 1 << 26  # pointers per slice of _spread (bounds its float64 copies)


def _spread(
    paths: NDArray[np.float64],
    counts: NDArray[np.uint8],
    children: NDArray[np.uint32],
    n_next: int,
) -> NDArray[np.float64]:
    """The next level's path counts: each node's count added to each of its children.

    Args:
        paths: (n,) the level's path counts.
        counts: (n,) its nodes' child counts.
        children: (sum(counts),) its child pointers, node-major.
        n_next: nodes of the next level.
    """
    first = np.zeros(paths.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=first[1:])
    # Node boundaries about _SPREAD_SLICE pointers apart.
    cuts = np.searchsorted(first, np.arange(0, int(first[-1]), _SPREAD_SLICE, dtype=np.int64))
    bounds = [*np.unique(cuts).tolist(), paths.shape[0]]
    out = np.zeros(n_next, dtype=np.float64)
    for a, b in itertools.pairwise(bounds):
        per_child = np.repeat(paths[a:b], counts[a:b])
        out += np.bincount(children[first[a] : first[b]], weights=per_child, minlength=n_next)
    return out


@dataclass(frozen=True)
class LevelInfo:
    """A level's entry in the header: ``nodes`` at payload words ``offset .. offset+words-1``."""

    nodes: int
    offset: int
    words: int


@dataclass
class SvdagFile:
    """A decoded file: its header object and its payload words."""

    header: dict[str, Any]
    words: NDArray[np.uint32]
    levels: list[LevelInfo] = field(default_factory=list)

    @property
    def depth(self) -> int:
        return int(self.header["depth"])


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
) -> bytes:
    """The bytes of a ``.svdag`` file of ``dag``.

    Args:
        dag: the minimal DAG, nodes in the order they are to be stored.
        voxels: number of set voxels.
        origin: mesh coordinates of the grid's minimum corner.
        voxel_size: edge of one voxel, in mesh units.
        extra: more header keys (``"stats"``, ``"builder"``, ...); must be JSON-able and
            deterministic for byte-identical rebuilds.
    """
    problem = grid_problem(origin, voxel_size, dag.depth)
    if problem is not None:
        raise ValueError(problem)
    words, infos = to_payload(dag)
    n_words = int(words.shape[0])
    payload = words.astype("<u4", copy=False).tobytes()
    del words  # a deep DAG's payload is gigabytes: hold at most two copies at once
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
    for key, value in (extra or {}).items():
        if key in header:
            raise ValueError(f"header key {key!r} is reserved")
        header[key] = value
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return b"".join((MAGIC, struct.pack("<Q", len(text)), text, payload))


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


def _need(cond: bool, message: str) -> None:
    if not cond:
        raise FormatError(message)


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


def _int_field(obj: Mapping[str, Any], key: str, where: str) -> int:
    value = obj.get(key)
    _need(
        isinstance(value, int) and not isinstance(value, bool),
        f"{where}: {key!r} must be an integer",
    )
    return int(value)  # type: ignore[arg-type]


def read_header(data: bytes | bytearray | memoryview) -> tuple[dict[str, Any], int]:
    """Parse magic, header length and JSON header.

    Returns:
        header: the JSON object.
        payload_offset: byte offset of the payload (``16 + H``).
    """
    buf = memoryview(data)
    _need(len(buf) >= 16, f"file is {len(buf)} bytes, shorter than the 16-byte preamble")
    _need(bytes(buf[:8]) == MAGIC, "not a .svdag file (bad magic)")
    (hlen,) = struct.unpack("<Q", buf[8:16])
    _need(hlen % 8 == 0, f"header length {hlen} is not a multiple of 8")
    _need(16 + hlen <= len(buf), f"header length {hlen} runs past the end of the file")
    try:
        text = bytes(buf[16 : 16 + hlen]).decode("utf-8")
        header = json.loads(text, parse_constant=_reject_constant)
    except FormatError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        # ValueError: JSONDecodeError, or an integer of too many digits
        raise FormatError(f"header is not UTF-8 JSON: {exc}") from None
    _need(isinstance(header, dict), "header is not a JSON object")
    return header, 16 + int(hlen)


def _check_header(header: dict[str, Any]) -> tuple[int, list[LevelInfo], int]:
    _need(header.get("format") == "svdag", "header 'format' is not 'svdag'")
    version = header.get("version")
    _need(
        isinstance(version, int) and not isinstance(version, bool) and version == VERSION,
        f"unsupported version {version!r} (this reader knows {VERSION})",
    )
    depth = _int_field(header, "depth", "header")
    _need(2 <= depth <= 30, f"depth {depth} out of range (2..30)")
    _need(header.get("leaf") == LEAF_KIND, f"leaf kind {header.get('leaf')!r} is not '4x4x4'")
    levels_raw = header.get("levels")
    _need(isinstance(levels_raw, list), "header 'levels' must be a list")
    assert isinstance(levels_raw, list)
    _need(len(levels_raw) == depth - 1, f"{len(levels_raw)} levels for depth {depth}")
    levels: list[LevelInfo] = []
    expect_offset = 0
    for i, lv in enumerate(levels_raw):
        _need(isinstance(lv, dict), f"level {i} is not an object")
        info = LevelInfo(
            nodes=_int_field(lv, "nodes", f"level {i}"),
            offset=_int_field(lv, "offset", f"level {i}"),
            words=_int_field(lv, "words", f"level {i}"),
        )
        _need(info.nodes >= 0 and info.words >= 0, f"level {i}: negative count")
        _need(info.offset == expect_offset, f"level {i}: offset {info.offset} != {expect_offset}")
        expect_offset += info.words
        levels.append(info)
    words = _int_field(header, "payload_words", "header")
    _need(words == expect_offset, f"payload_words {words} != sum of level words {expect_offset}")
    _need(_int_field(header, "voxels", "header") >= 0, "voxels is negative")
    _int_field(header, "payload_crc32", "header")
    grid = header.get("grid")
    _need(isinstance(grid, dict), "header 'grid' must be an object")
    assert isinstance(grid, dict)
    origin = grid.get("origin")
    _need(
        isinstance(origin, list) and len(origin) == 3 and all(_finite(c) for c in origin),
        "grid origin must be three finite numbers",
    )
    size = grid.get("voxel_size")
    _need(
        isinstance(size, int | float) and _finite(size) and size > 0,
        "grid voxel_size must be a positive finite number",
    )
    assert isinstance(origin, list)
    assert isinstance(size, int | float)
    problem = grid_problem((origin[0], origin[1], origin[2]), size, depth)
    _need(problem is None, str(problem))
    return depth, levels, words


def decode(data: bytes | bytearray | memoryview, *, check_crc: bool = True) -> SvdagFile:
    """Parse a file's bytes; checks magic, header and crc, not the node structure."""
    header, start = read_header(data)
    _depth, levels, nwords = _check_header(header)
    buf = memoryview(data)
    _need(
        len(buf) - start == 4 * nwords,
        f"payload is {len(buf) - start} bytes, header says {4 * nwords}",
    )
    payload = buf[start:]
    if check_crc:
        crc = zlib.crc32(payload)
        _need(crc == header["payload_crc32"], f"payload crc32 {crc:#010x} does not match header")
    words = np.frombuffer(payload, dtype="<u4").astype(np.uint32, copy=False)
    return SvdagFile(header=header, words=words, levels=levels)


def to_nodes(f: SvdagFile) -> DagNodes:
    """Validate the payload's node structure and return it as :class:`DagNodes`.

    Checks: masks use bits 0-7 only and are non-zero (but an empty root); every
    pointer is the start of a node of the next level; the pointed-to nodes tile
    their level exactly, from its first word to its last (so every node is reachable
    and every word is a node's); node counts match the header; the voxel count
    matches the header.
    """
    levels = f.levels
    _need(levels[0].nodes == 1, f"level 0 holds {levels[0].nodes} nodes, not 1 (the root)")
    interior: list[InteriorLevel] = []
    # Word indices (absolute) of the nodes of the current level, in storage order.
    starts = np.zeros(1, dtype=np.int64)
    for li in range(f.depth - 2):
        masks = _level_masks(f.words, starts, levels[li], li)
        if li == 0 and masks[0] == 0:
            empty = DagNodes(f.depth, _empty_levels(levels, masks), np.zeros(0, np.uint64))
            return _voxels_checked(empty, f.header)
        _need(bool(np.all(masks != 0)), f"level {li}: a node below the root has no children")
        children, starts = _child_pointers(f.words, starts, levels[li], levels[li + 1], li)
        interior.append(InteriorLevel(masks=masks, children=children))
    leaves = _leaves(f.words, starts, levels[-1], f.depth)
    return _voxels_checked(DagNodes(depth=f.depth, interior=interior, leaves=leaves), f.header)


def _level_masks(
    words: NDArray[np.uint32], starts: NDArray[np.int64], info: LevelInfo, li: int
) -> NDArray[np.uint8]:
    """(n,) the child masks of an interior level's nodes, which start at the (n,) word
    indices ``starts``; checks that the nodes tile the level's words exactly."""
    end = info.offset + info.words
    _need(
        info.words > 0 and int(starts[-1]) < end,
        f"level {li}: its {info.words} words cannot hold its nodes",
    )
    _need(
        int(starts[0]) == info.offset,
        f"level {li}: its first word {info.offset} is not a node (no pointer reaches it)",
    )
    masks_w = words[starts]
    _need(not np.any(masks_w >> 8), f"level {li}: a child mask uses bits 8-31")
    masks = masks_w.astype(np.uint8)
    sizes = 1 + popcount8(masks).astype(np.int64)
    _need(
        bool(np.all(starts[1:] == starts[:-1] + sizes[:-1])) and starts[-1] + sizes[-1] == end,
        f"level {li}: nodes do not tile words {info.offset}..{end - 1}",
    )
    return masks


def _empty_levels(levels: list[LevelInfo], root_mask: NDArray[np.uint8]) -> list[InteriorLevel]:
    """The interior levels of an empty grid: the empty root, then empty levels."""
    _need(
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
    _need(bool(np.all(rel < nxt.words)), f"level {li}: a child pointer leaves level {li + 1}")
    # The pointed-to words, in order, are the next level's node starts.
    pointed = np.zeros(nxt.words, dtype=bool)
    pointed[rel] = True
    child_starts = np.flatnonzero(pointed) + nxt.offset
    _need(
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
        _need(info.words == 2, "depth 2: the root leaf must be 2 words")
    _need(info.words == 2 * info.nodes, "leaf level words != 2 x nodes")
    expect = info.offset + 2 * np.arange(info.nodes, dtype=np.int64)
    _need(
        len(starts) == info.nodes and bool(np.all(starts == expect)),
        "leaf pointers do not land on leaf starts",
    )
    lw = words[info.offset : info.offset + info.words].astype(np.uint64)
    leaves = lw[0::2] | (lw[1::2] << np.uint64(32))
    if depth > 2 or info.nodes != 1 or leaves[0] != 0:
        _need(bool(np.all(leaves != 0)) or depth == 2, "a leaf below the root is empty")
    return leaves


def _voxels_checked(dag: DagNodes, header: Mapping[str, Any]) -> DagNodes:
    """``dag``, once its voxel count is the header's."""
    voxels = dag.voxel_count()
    claimed = header["voxels"]
    _need(voxels == claimed, f"the DAG holds {voxels} voxels, the header says {claimed}")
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
