"""The node-structure checks of a payload in one pass of chunks (checks 18-29).

:func:`scan` runs the checks of ``format.to_nodes`` that are linear in the payload
(``docs/format.md``, checks 18-29: masks, tiling, pointer bounds, pointer targets,
leaves) level by level, root first, over chunks of :data:`CHUNK` words read from a
:class:`~svdag._words.Words` source, and returns each level's node starts as a bitmap
(:class:`~svdag._words.LevelStarts`, one bit a word). Memory: the bitmaps, one byte per
word of the level below the one being read (its pointer targets, packed into its bitmap
at the level's end) and one chunk's temporaries; never per-node arrays of the whole DAG.

Within a level the checks run in the order of ``to_nodes`` whatever chunk a failure lies
in (each chunk records its first failure of each check; the level's end raises the first
in the documented order), so a file gets the message ``to_nodes`` gives it.

May import: numpy, :mod:`svdag._checks`, :mod:`svdag._words`, :mod:`svdag.nodes`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from svdag import _fast
from svdag._checks import need
from svdag._words import ArrayWords, LevelStarts, Words
from svdag.exceptions import FormatError
from svdag.nodes import popcount8

__all__ = ["CHUNK", "scan"]

CHUNK = 1 << 22
"""Words per chunk (a multiple of 8): 16 MiB of payload, about 100 MiB of temporaries."""


class LevelInfo(Protocol):
    """A level's header entry (:class:`svdag.format.LevelInfo`)."""

    @property
    def nodes(self) -> int: ...
    @property
    def offset(self) -> int: ...
    @property
    def words(self) -> int: ...


# The order of to_nodes' checks within an interior level.
_ORDER = ("mask_bits", "tiling", "empty", "pointer")


@dataclass
class _Level:
    """One interior level's pass: the failures met so far and the tiling's carry."""

    li: int
    end: int
    carry: int
    root_mask: int = -1
    failed: dict[str, str] = field(default_factory=dict)

    def fail(self, check: str, message: str) -> None:
        self.failed.setdefault(check, message)

    def raise_first(self, checks: Sequence[str]) -> None:
        for check in checks:
            if check in self.failed:
                raise FormatError(self.failed[check])


def scan(src: Words, levels: Sequence[LevelInfo], depth: int) -> list[LevelStarts]:
    """Checks 18-29 of a payload whose header passed ``format.decode``'s checks.

    Returns:
        every level's node starts, root first (an empty grid: the root, then empty
        levels).

    Raises:
        FormatError: the first check that fails, with ``to_nodes``' message.
    """
    need(levels[0].nodes == 1, f"level 0 holds {levels[0].nodes} nodes, not 1 (the root)")
    root_words = levels[0].words
    bits = np.zeros(max(1, -(-root_words // 8)), dtype=np.uint8)
    bits[0] = 1
    out: list[LevelStarts] = []
    for li in range(depth - 2):
        info, nxt = levels[li], levels[li + 1]
        here = LevelStarts(info.offset, info.words, info.nodes, bits)
        out.append(here)
        below = _interior(src, here, nxt, li)
        if below is None:  # the empty root
            empty = np.zeros(0, dtype=np.uint8)
            out.extend(LevelStarts(lv.offset, 0, 0, empty) for lv in levels[li + 1 : -1])
            out.append(LevelStarts(levels[-1].offset, 0, 0, None))
            return out
        bits = below
    _leaves(src, bits, levels[-1], depth)
    out.append(LevelStarts(levels[-1].offset, levels[-1].words, levels[-1].nodes, None))
    return out


def _interior(src: Words, here: LevelStarts, nxt: LevelInfo, li: int) -> NDArray[np.uint8] | None:
    """Checks 19-25 of interior level ``li``; the next level's start bitmap (None: the
    root is empty, and the levels below it are)."""
    end = here.offset + here.words
    need(here.words > 0, f"level {li}: its {here.words} words cannot hold its nodes")
    assert here.bits is not None
    need(
        bool(here.bits[0] & 1),
        f"level {li}: its first word {here.offset} is not a node (no pointer reaches it)",
    )
    state = _Level(li=li, end=end, carry=here.offset)
    pointed = np.zeros(nxt.words, dtype=np.uint8)
    if isinstance(src, ArrayWords) and _fast.available():
        _compiled_pass(src, here, nxt, state, pointed)
    else:
        for a in range(0, here.words, CHUNK):
            b = min(a + CHUNK, here.words)
            _chunk(src, here, nxt, state, pointed, a, b)
    if state.carry != end:
        state.fail("tiling", f"level {li}: nodes do not tile words {here.offset}..{end - 1}")
    state.raise_first(_ORDER[:2])
    if li == 0 and state.root_mask == 0:
        need(nxt.nodes == 0 and nxt.words == 0, "empty root but deeper levels are not empty")
        return None
    state.raise_first(_ORDER[2:])
    found = int(np.count_nonzero(pointed))
    need(
        found == nxt.nodes,
        f"level {li + 1}: {found} nodes are pointed to, header says {nxt.nodes}",
    )
    return np.packbits(pointed, bitorder="little")


def _compiled_pass(
    src: ArrayWords, here: LevelStarts, nxt: LevelInfo, state: _Level, pointed: NDArray[np.uint8]
) -> None:
    """The level's pass of :func:`_chunk`, compiled (:func:`svdag._fast.scan_level`)."""
    assert here.bits is not None
    failed, state.carry, state.root_mask = _fast.scan_level(
        src.array, here.offset, here.words, here.bits, nxt.offset, nxt.words, pointed, state.li
    )
    li = state.li
    messages = (
        (_fast.MASK_BITS, "mask_bits", f"level {li}: a child mask uses bits 8-31"),
        (
            _fast.TILING,
            "tiling",
            f"level {li}: nodes do not tile words {here.offset}..{state.end - 1}",
        ),
        (_fast.EMPTY, "empty", f"level {li}: a node below the root has no children"),
        (_fast.POINTER, "pointer", f"level {li}: a child pointer leaves level {li + 1}"),
    )
    for flag, check, message in messages:
        if failed & flag:
            state.fail(check, message)


def _chunk(
    src: Words,
    here: LevelStarts,
    nxt: LevelInfo,
    state: _Level,
    pointed: NDArray[np.uint8],
    a: int,
    b: int,
) -> None:
    """Words ``a .. b - 1`` of the level (relative): their masks, the tiling so far and
    their pointers, marked in ``pointed``."""
    li = state.li
    assert here.bits is not None
    w = src.read(here.offset + a, here.offset + b)
    is_start = np.unpackbits(here.bits[a // 8 : (b + 7) // 8], bitorder="little", count=b - a)
    local = np.flatnonzero(is_start)
    masks = w[local]
    if np.any(masks >> np.uint32(8)):
        state.fail("mask_bits", f"level {li}: a child mask uses bits 8-31")
    if li == 0 and a == 0:
        state.root_mask = int(masks[0])
    _tiling(state, local + (here.offset + a), popcount8(masks & np.uint32(0xFF)), here, b)
    if (li > 0 or state.root_mask != 0) and not np.all(masks != 0):
        state.fail("empty", f"level {li}: a node below the root has no children")
    is_start = is_start.view(bool)
    rel = w[~is_start] - np.uint32(nxt.offset)  # uint32: below the level wraps past its end
    outside = rel >= np.uint32(nxt.words)
    if np.any(outside):
        state.fail("pointer", f"level {li}: a child pointer leaves level {li + 1}")
        rel = rel[~outside]
    pointed[rel] = 1


def _tiling(
    state: _Level, starts: NDArray[np.int64], counts: NDArray[np.uint8], here: LevelStarts, b: int
) -> None:
    """Each node starts where the one before ends (``state.carry`` across chunks)."""
    if starts.size == 0:
        ok = state.carry >= here.offset + b
    else:
        ends = starts + 1 + counts.astype(np.int64)
        ok = int(starts[0]) == state.carry and bool(np.all(starts[1:] == ends[:-1]))
        state.carry = int(ends[-1])
    if not ok:
        state.fail(
            "tiling", f"level {state.li}: nodes do not tile words {here.offset}..{state.end - 1}"
        )


def _leaves(src: Words, bits: NDArray[np.uint8], info: LevelInfo, depth: int) -> None:
    """Checks 26-29 of the leaf level, whose pointer targets are the bitmap ``bits``."""
    if depth == 2:
        need(info.words == 2, "depth 2: the root leaf must be 2 words")
    need(info.words == 2 * info.nodes, "leaf level words != 2 x nodes")
    if depth > 2:
        # Exactly the even words: bits 0, 2, 4, 6 of every byte (0x55), the tail too.
        full, tail = divmod(info.words, 8)
        ok = bool(np.all(bits[:full] == 0x55))
        if tail:
            ok = ok and int(bits[full]) == 0x55 & ((1 << tail) - 1)
        need(ok, "leaf pointers do not land on leaf starts")
    else:
        need(info.nodes == 1, "leaf pointers do not land on leaf starts")
    if depth == 2:
        return
    for a in range(0, info.words, CHUNK):
        w = src.read(info.offset + a, info.offset + min(a + CHUNK, info.words))
        need(bool(np.all((w[0::2] | w[1::2]) != 0)), "a leaf below the root is empty")
