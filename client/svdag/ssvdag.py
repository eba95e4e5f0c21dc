"""The SSVDAG encoding of a ``.svdag`` file: read and check it (docs/format.md, ssvdag).

An SSVDAG file is a version 2 file whose header says ``"encoding": "ssvdag"``: its
payload stores a DAG minimal under the 8 mirrors (:mod:`svdag.symmetric`), each level as
16-bit halfwords (an interior node is a header of child mask and long-pointer flags, then
a 16- or 32-bit pointer per child, each with the mirror to apply to the child; a leaf is a
64-bit mask). :func:`read_symmetric` checks the payload and gives the
:class:`~svdag.symmetric.SymmetricDag`; :func:`to_nodes` and :func:`decode_ssvdag` give
the plain DAG of the same voxels. Every check failure is a :class:`FormatError` naming
the problem. Vectorized over each level; the only loops run over levels, slices and the
doubling steps of :func:`_walk`.

May import: numpy, :mod:`svdag.format`, :mod:`svdag.nodes`, :mod:`svdag.symmetric`,
:mod:`svdag._checks`, :mod:`svdag.voxel_order`, :mod:`svdag.exceptions`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag import format as fmt
from svdag._checks import int_field, is_int, need
from svdag.nodes import DagNodes, popcount8
from svdag.symmetric import COSET_MIN, SymmetricDag, SymmetricLevel, analyse, to_plain
from svdag.voxel_order import subtree_counts

__all__ = [
    "ENCODING",
    "MAX_LONG",
    "NTH_BIT",
    "SHORT_BITS",
    "SHORT_NODES",
    "decode_ssvdag",
    "is_ssvdag",
    "read_symmetric",
    "short_starts",
    "to_nodes",
]

ENCODING = "ssvdag"
"""The header's ``"encoding"`` of an SSVDAG file (and the key of its own object)."""
VERSION = 2
SHORT_BITS = 13
"""Bits of a short pointer's node number (beside its 3 mirror bits)."""
SHORT_NODES = 1 << SHORT_BITS
"""A pointer is short exactly when its target is among the first 8192 nodes of its level."""
MAX_LONG = (1 << 29) - 1
"""The largest value of a long pointer (a halfword offset or a leaf number)."""
_NODE_MAX = 17  # halfwords of the largest interior node: header, 8 long pointers
_SLICE = 1 << 20  # nodes per slice of the pointer reads

NTH_BIT = np.array(
    [[c for c in range(8) if (m >> c) & 1] + [0] * (8 - bin(m).count("1")) for m in range(256)],
    dtype=np.uint8,
)
"""(256, 8): row ``mask`` lists its set bits, ascending (then zeros)."""


def is_ssvdag(header: Mapping[str, Any]) -> bool:
    """Whether a (decoded) header is an SSVDAG file's."""
    return header.get("encoding") == ENCODING


def _root_mirror(header: Mapping[str, Any]) -> int:
    """The header's SSVDAG keys, checked: the root's mirror."""
    need(is_ssvdag(header), f"header 'encoding' is not {ENCODING!r}")
    version = header.get("version")
    need(is_int(version) and version == VERSION, f"ssvdag: version {version!r} is not 2")
    meta = header.get(ENCODING)
    need(isinstance(meta, dict), "header 'ssvdag' must be an object")
    assert isinstance(meta, dict)
    root = int_field(meta, "root_mirror", "ssvdag")
    need(0 <= root <= 7, f"ssvdag: root_mirror {root} is not a mirror (0..7)")
    return root


def _halfwords(words: NDArray[np.uint32], info: fmt.LevelInfo) -> NDArray[np.uint16]:
    """A level's words as little-endian halfwords, low half first: (2 words,)."""
    level = np.ascontiguousarray(words[info.offset : info.offset + info.words], dtype="<u4")
    halves: NDArray[np.uint16] = level.view("<u2")
    return halves


def _sizes(headers: NDArray[np.uint16]) -> NDArray[np.int64]:
    """Halfwords of nodes with these headers: 1 + children + long children."""
    h = headers.astype(np.uint16)
    return 1 + popcount8(h & 0xFF).astype(np.int64) + popcount8(h >> 8).astype(np.int64)


def _walk(hw: NDArray[np.uint16], count: int, li: int) -> tuple[NDArray[np.int64], int]:
    """The first halfwords of a level's first ``count`` nodes, one after another from 0,
    and the halfword after the last of them.

    By doubling: ``jump`` maps a position to the one ``2^r`` nodes on, so each step
    doubles the known prefix of the chain (``log2(count)`` steps over ``17 count`` positions).
    """
    if count == 0:
        return np.zeros(0, dtype=np.int64), 0
    reach = min(int(hw.shape[0]), _NODE_MAX * count + 1)
    need(reach > 0, f"level {li}: its words cannot hold its nodes")
    jump = np.empty(reach + 1, dtype=np.int64)
    jump[:reach] = np.minimum(np.arange(reach) + _sizes(hw[:reach]), reach)
    jump[reach] = reach  # past the region: stays there
    chain = np.zeros(1, dtype=np.int64)
    while chain.shape[0] < count:
        chain = np.concatenate([chain, jump[chain]])
        jump = jump[jump]
    chain = chain[:count]
    need(int(chain[-1]) < reach, f"level {li}: nodes do not tile its halfwords")
    end = int(np.minimum(chain[-1] + _sizes(hw[chain[-1] : chain[-1] + 1]), reach)[0])
    return chain, end


@dataclass
class _Pointers:
    """The pointers of one interior level, node-major in child order."""

    long: NDArray[np.bool_]  # (k,) a 32-bit pointer
    value: NDArray[np.int64]  # (k,) node number (short), halfword offset or leaf (long)
    mirror: NDArray[np.uint8]  # (k,)


def _parse_level(
    hw: NDArray[np.uint16], starts: NDArray[np.int64], li: int
) -> tuple[NDArray[np.uint8], _Pointers]:
    """The masks and pointers of an interior level whose nodes start at ``starts``;
    checks the headers and that the nodes tile the level's halfwords."""
    total = int(hw.shape[0])
    need(int(starts[-1]) < total, f"level {li}: its words cannot hold its nodes")
    headers = hw[starts]
    masks = (headers & 0xFF).astype(np.uint8)
    flags = (headers >> 8).astype(np.uint8)
    need(not np.any(flags & ~masks), f"level {li}: a long-pointer flag names an absent child")
    ends = starts + _sizes(headers)
    end = int(ends[-1])
    need(
        bool(np.all(ends[:-1] == starts[1:]))
        and (end == total or (end == total - 1 and int(hw[end]) == 0)),
        f"level {li}: nodes do not tile its halfwords 0..{total - 1}",
    )
    return masks, _pointers(hw, starts, masks, flags)


def _pointers(
    hw: NDArray[np.uint16],
    starts: NDArray[np.int64],
    masks: NDArray[np.uint8],
    flags: NDArray[np.uint8],
) -> _Pointers:
    """Read every pointer of nodes that tile a level (in slices of nodes)."""
    counts = popcount8(masks).astype(np.int64)
    first = np.zeros(masks.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=first[1:])
    k = int(first[-1])
    out = _Pointers(np.zeros(k, bool), np.zeros(k, np.int64), np.zeros(k, np.uint8))
    for a in range(0, masks.shape[0], _SLICE):
        b = min(a + _SLICE, masks.shape[0])
        owner = np.repeat(np.arange(a, b), counts[a:b])
        local = np.arange(int(first[a]), int(first[b])) - first[owner]
        c = NTH_BIT[masks[owner], local]
        f = flags[owner]
        long = ((f >> c) & 1).astype(bool)
        below = f & ((np.uint8(1) << c) - np.uint8(1))
        pos = starts[owner] + 1 + local + popcount8(below)
        low = hw[pos].astype(np.int64)
        high = np.where(long, hw[np.minimum(pos + 1, hw.shape[0] - 1)], 0).astype(np.int64)
        word = low | (high << 16)
        part = slice(int(first[a]), int(first[b]))
        out.long[part] = long
        out.value[part] = np.where(long, word & MAX_LONG, low & (SHORT_NODES - 1))
        out.mirror[part] = np.where(long, word >> 29, low >> SHORT_BITS).astype(np.uint8)
    return out


def _interior_targets(
    p: _Pointers, hw: NDArray[np.uint16], nodes: int, li: int
) -> tuple[NDArray[np.uint32], NDArray[np.int64]]:
    """Level ``li``'s pointers as node numbers of interior level ``li + 1``, and that
    level's node starts: its first 8192 nodes walked from halfword 0, the others where
    the long pointers land."""
    short_n = min(SHORT_NODES, nodes)
    short = ~p.long
    need(
        bool(np.all(p.value[short] < short_n)),
        f"level {li}: a short pointer leaves level {li + 1} (it has {nodes} nodes)",
    )
    need(
        nodes > SHORT_NODES or not np.any(p.long),
        f"level {li}: a long pointer, but level {li + 1} has {nodes} <= {SHORT_NODES} nodes",
    )
    walked, end = _walk(hw, short_n, li + 1)
    offsets = p.value[p.long]
    need(
        bool(np.all(offsets < hw.shape[0])),
        f"level {li}: a long pointer leaves level {li + 1}",
    )
    need(
        bool(np.all(offsets >= end)),
        f"level {li}: a long pointer lands among the first {SHORT_NODES} nodes of level "
        f"{li + 1} (a short pointer's target, or no node)",
    )
    pointed = np.zeros(hw.shape[0], dtype=bool)
    pointed[offsets] = True
    landed = np.flatnonzero(pointed)
    del pointed
    starts = np.concatenate([walked, landed])
    need(
        starts.shape[0] == nodes,
        f"level {li + 1}: {starts.shape[0]} nodes are reached, header says {nodes}",
    )
    children = np.empty(p.value.shape[0], dtype=np.uint32)
    children[short] = p.value[short]
    children[p.long] = short_n + np.searchsorted(landed, offsets)
    _all_pointed(children[short], short_n, li + 1)
    return children, starts


def _all_pointed(targets: NDArray[np.integer], n: int, level: int) -> None:
    """Every node ``0..n-1`` of a level is the target of a pointer."""
    hit = np.bincount(targets, minlength=n) if targets.size else np.zeros(n, np.int64)
    missing = np.flatnonzero(hit[:n] == 0)
    need(
        missing.size == 0,
        f"level {level}: node {int(missing[0]) if missing.size else 0} is not pointed to",
    )


def _leaf_targets(p: _Pointers, nodes: int, li: int) -> NDArray[np.uint32]:
    """Level ``li``'s pointers as leaf numbers (short and long pointers hold them)."""
    need(
        bool(np.all(p.value < nodes)),
        f"level {li}: a pointer leaves the leaf level (it has {nodes} leaves)",
    )
    need(
        bool(np.all(p.long == (p.value >= SHORT_NODES))),
        f"level {li}: a pointer's width does not match its leaf (short exactly below "
        f"{SHORT_NODES})",
    )
    _all_pointed(p.value, nodes, li + 1)
    return p.value.astype(np.uint32)


def _leaves(words: NDArray[np.uint32], info: fmt.LevelInfo, depth: int) -> NDArray[np.uint64]:
    """(m,) uint64 leaf masks of the leaf level (two words a leaf, low word first)."""
    need(info.words == 2 * info.nodes, "leaf level words != 2 x nodes")
    pairs = np.ascontiguousarray(words[info.offset : info.offset + info.words], dtype="<u4")
    leaves = pairs.view("<u8").astype(np.uint64)
    need(depth == 2 or bool(np.all(leaves != 0)), "a leaf below the root is empty")
    return leaves


def _empty(f: fmt.SvdagFile, root: NDArray[np.uint8]) -> list[SymmetricLevel]:
    """The interior levels of an empty grid (an empty root, empty levels below)."""
    need(
        all(lv.nodes == 0 and lv.words == 0 for lv in f.levels[1:]),
        "empty root but deeper levels are not empty",
    )
    none = (np.zeros(0, np.uint32), np.zeros(0, np.uint8))
    levels = [SymmetricLevel(root, *none)]
    levels += [SymmetricLevel(np.zeros(0, np.uint8), *none) for _ in f.levels[1:-1]]
    return levels


def _interior(f: fmt.SvdagFile) -> list[SymmetricLevel] | None:
    """The interior levels, root first; None for an empty root."""
    levels: list[SymmetricLevel] = []
    starts = np.zeros(1, dtype=np.int64)
    for li in range(f.depth - 2):
        masks, p = _parse_level(_halfwords(f.words, f.levels[li]), starts, li)
        if li == 0 and masks[0] == 0:
            return None
        need(bool(np.all(masks != 0)), f"level {li}: a node below the root has no children")
        nxt = f.levels[li + 1]
        if li + 1 < f.depth - 2:
            children, starts = _interior_targets(p, _halfwords(f.words, nxt), nxt.nodes, li)
        else:
            children = _leaf_targets(p, nxt.nodes, li)
        levels.append(SymmetricLevel(masks, children, p.mirror))
    return levels


def read_symmetric(f: fmt.SvdagFile, *, check_minimal: bool = True) -> SymmetricDag:
    """Check an SSVDAG file's payload and return its symmetric DAG (in file order).

    Args:
        f: a decoded file (:func:`svdag.format.decode`: header, crc and sections checked).
        check_minimal: also check that no level stores two nodes equal up to a mirror.

    Raises:
        FormatError: the SSVDAG keys or the payload break docs/format.md, "The ssvdag encoding".
    """
    root = _root_mirror(f.header)
    need(f.levels[0].nodes == 1, f"level 0 holds {f.levels[0].nodes} nodes, not 1 (the root)")
    if f.depth == 2:
        need(f.levels[0].words == 2, "depth 2: the root leaf must be 2 words")
        interior: list[SymmetricLevel] | None = []
    else:
        interior = _interior(f)
    if interior is None:
        empty_root = np.zeros(1, dtype=np.uint8)
        interior, leaves = _empty(f, empty_root), np.zeros(0, dtype=np.uint64)
    else:
        leaves = _leaves(f.words, f.levels[-1], f.depth)
    sym = SymmetricDag(f.depth, interior, leaves, [], root)
    found = analyse(sym, check_minimal=check_minimal)
    sym.groups = found.groups
    _check_mirrors(sym)
    need(
        found.minimal is not False,
        "the SSVDAG is not minimal: one level holds two nodes equal up to a mirror",
    )
    return sym


def _check_mirrors(sym: SymmetricDag) -> None:
    """Every pointer's mirror (and the root's) is the smallest of its coset under its
    target's invariance group, the one form of each pointer."""
    for li, (lvl, below) in enumerate(zip(sym.interior, sym.groups[1:], strict=True)):
        normal = COSET_MIN[below[lvl.children], lvl.transforms]
        bad = np.flatnonzero(normal != lvl.transforms)
        need(
            bad.size == 0,
            f"level {li}: a pointer's mirror {lvl.transforms[bad[:1]].tolist()} is not the "
            "smallest of its coset under its child's symmetry group",
        )
    root = sym.root_transform
    need(
        int(COSET_MIN[sym.groups[0][0], root]) == root,
        f"ssvdag: root_mirror {root} is not the smallest of its coset under the root's "
        "symmetry group",
    )


def to_nodes(f: fmt.SvdagFile, *, check_minimal: bool = True) -> DagNodes:
    """The plain DAG of a decoded SSVDAG file (as :func:`svdag.format.to_nodes` for v1).

    Args:
        f: a decoded file.
        check_minimal: also check that no level stores two nodes equal up to a mirror.

    Raises:
        FormatError: the payload is invalid, not minimal, or holds another voxel count;
            with colours, the stored subtree counts are not the stored nodes' or the
            colour stream is not valid SVCC of one colour a voxel.
    """
    sym = read_symmetric(f, check_minimal=check_minimal)
    plain = to_plain(sym)
    voxels, claimed = plain.voxel_count(), f.header["voxels"]
    need(voxels == claimed, f"the DAG holds {voxels} voxels, the header says {claimed}")
    if f.counts is not None:
        fmt.check_counts(
            f.counts, subtree_counts(DagNodes(sym.depth, list(sym.interior), sym.leaves))
        )
    f.color_stream()
    return plain


def decode_ssvdag(data: bytes | bytearray | memoryview, *, check_minimal: bool = True) -> DagNodes:
    """The plain DAG of an SSVDAG file's bytes: every check of the file and its payload.

    Raises:
        FormatError: the file is not a valid SSVDAG file; the message says why.
    """
    f = fmt.decode(data)
    need(is_ssvdag(f.header), f"header 'encoding' is not {ENCODING!r}")
    return to_nodes(f, check_minimal=check_minimal)


def short_starts(f: fmt.SvdagFile, level: int) -> NDArray[np.int64]:
    """The first halfwords of an interior level's first ``min(8192, nodes)`` nodes, the
    targets of its short pointers (a tracer's per-level table), of a checked file."""
    info = f.levels[level]
    starts, _ = _walk(_halfwords(f.words, info), min(SHORT_NODES, info.nodes), level)
    return starts
