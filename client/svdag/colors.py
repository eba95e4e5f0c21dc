"""The compressed colour stream: one 8-bit sRGB colour per voxel, in blocks of variable rate.

After Dolonius et al. 2017/2019 ("Compressing Color Data for Voxelized Surface Geometry")
and HashDAG (Careil et al. 2020). The colours are one array in the DAG's depth-first voxel
order, cut into *blocks* of consecutive voxels. A block holds two RGB endpoints ``e0``,
``e1`` and a ``b``-bit weight ``w`` per voxel; voxel ``i`` of the block decodes as
``round(lerp(e0, e1, w_i / (2^b - 1)))``, per channel, in exact integers::

    D = 2^b - 1
    c = (e0 * (D - w) + e1 * w + (D - 1) // 2) // D      (b >= 1; D is odd: no ties)
    c = e0                                                (b = 0: the block is one colour)

A *raw* block stores each voxel's colour in 24 bits instead. :func:`encode` grows blocks
greedily and picks for each the mode and length of fewest bits per voxel such that every
channel of every voxel decodes within ``max_error`` of the input (0: lossless).

Byte layout (all integers little-endian; ``S = 2^k`` voxels a *chunk*)::

    offset  size        field
    0       4           magic b"SVCC"
    4       1           version, 1
    5       1           k, chunk_log2, 1..12: a block never crosses a multiple of S
    6       1           max_error E the encoder guaranteed (0..255; 0: lossless)
    7       1           reserved, 0
    8       8           n, voxels (u64)
    16      8           m, blocks (u64)
    24      8           W, bits of the weight section (u64)
    32      8 (C + 1)   first_block[c], u64, c = 0..C, C = ceil(n / S): chunk c holds
                        blocks first_block[c] .. first_block[c + 1] - 1;
                        first_block[0] = 0, first_block[C] = m, at least one block each
    ..      8 C         weight_base[c], u64: bit offset of chunk c's weights in the
                        weight section
    ..      ceil(m R / 8)   block records, R = 2k + 57 bits each, bit-packed (below)
    ..      ceil(W / 8)     weight section, bit-packed (below)

The stream ends there: its length is exactly the sum above. Bit-packed sections are
LSB-first: bit ``p`` of a section is bit ``p % 8`` of its byte ``p // 8``, and a field of
``w`` bits at bit ``p`` is the unsigned integer of bits ``p .. p + w - 1``, the first the
least significant. Each section starts on a byte; the padding bits of its last byte are 0.

Block record ``j`` starts at bit ``j R`` of its section; its fields, in this order:

- ``start``, ``k`` bits: the block's first voxel minus ``S c`` (``c``: the block's chunk);
  0 for the chunk's first block, strictly increasing within a chunk, less than the
  chunk's voxel count. A block ends where the next block (or chunk, or stream) begins.
- ``offset``, ``k + 5`` bits: the bit offset of the block's weights from ``weight_base[c]``.
- ``mode``, 4 bits: ``b`` = 0..8 (``b`` bits a voxel), or 9 for raw (24 bits a voxel);
  10..15 are invalid.
- ``e0`` red, green, blue, then ``e1`` red, green, blue, 8 bits each. ``e1 = e0`` in a
  mode-0 block; both are 0 in a raw block.

Weights are contiguous: every block's weights follow the previous block's, chunk by
chunk (``weight_base[c + 1] = weight_base[c] +`` the bits of chunk ``c``'s blocks), and
``W`` is their total. The weight of voxel ``v`` of a block whose first voxel is ``s``
lies at bit ``weight_base[c] + offset + (v - s) bits(mode)``; a raw colour is one 24-bit
field ``r | g << 8 | b << 16``.

Finding voxel ``v``'s colour is ``O(log S)``: its chunk is ``c = v >> k``, its block the
last of ``first_block[c] .. first_block[c + 1] - 1`` whose ``start <= v - S c``
(a binary search over fixed-width records), then one field read. The decoder checks all
of the above and raises :class:`~svdag.exceptions.FormatError` on any violation; every
array it allocates is bounded by the stream's length (``n <= 4096 * 24 / R`` voxels per
``R`` bits of block record, so at most about 1200 voxels a byte).

May import: numpy and :mod:`svdag.exceptions` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from svdag.exceptions import FormatError

__all__ = ["ColorStats", "ColorStream", "decode", "decode_at", "encode", "measure"]

MAGIC = b"SVCC"
VERSION = 1
HEADER_BYTES = 32
CHUNK_LOG2 = 12
"""The chunk size the encoder writes (``S = 4096`` voxels); the decoder reads 1..12."""
MAX_CHUNK_LOG2 = 12
RAW_MODE = 9
RAW_BITS = 24
MAX_LERP_BITS = 8
_BATCH = 1 << 18
_NEAR = np.arange(-1, 3, dtype=np.int64)


def record_bits(chunk_log2: int) -> int:
    """Bits of one block record for chunks of ``2^chunk_log2`` voxels."""
    return 2 * chunk_log2 + 5 + 4 + 48


def _mode_bits(modes: NDArray[np.int64]) -> NDArray[np.int64]:
    """Weight bits a voxel for each block mode (``b``, or 24 for raw)."""
    return np.where(modes == RAW_MODE, RAW_BITS, modes)


def lerp_levels(e0: NDArray[np.int64], e1: NDArray[np.int64], bits: int) -> NDArray[np.int64]:
    """(2^bits, 3) int64: the colour of every weight of a ``bits``-bit block ``e0``..``e1``."""
    if bits == 0:
        return e0.reshape(1, 3).astype(np.int64)
    d = (1 << bits) - 1
    w = np.arange(d + 1, dtype=np.int64)[:, None]
    levels: NDArray[np.int64] = (e0 * (d - w) + e1 * w + (d - 1) // 2) // d
    return levels


# --- bit packing ---------------------------------------------------------------------------


def _pack_bits(values: NDArray[np.uint64], widths: NDArray[np.int64]) -> bytes:
    """``values[i]`` in ``widths[i]`` bits each (``<= 57``), LSB-first, padded to a byte."""
    total = int(widths.sum())
    bits = np.zeros(total, dtype=np.uint8)
    ends = np.cumsum(widths)
    for lo in range(0, values.size, _BATCH):
        w = widths[lo : lo + _BATCH]
        first = int(ends[lo] - widths[lo]) if lo < values.size else 0
        starts = ends[lo : lo + _BATCH] - w
        count = int(w.sum())
        position = np.arange(count, dtype=np.int64) - np.repeat(starts - first, w)
        spread = np.repeat(values[lo : lo + _BATCH], w) >> position.astype(np.uint64)
        bits[first : first + count] = (spread & np.uint64(1)).astype(np.uint8)
    return np.packbits(bits, bitorder="little").tobytes()


def _read_bits(
    section: NDArray[np.uint8], offsets: NDArray[np.int64], width: int
) -> NDArray[np.uint64]:
    """The ``width``-bit (``<= 56``) fields at bit ``offsets`` of ``section``.

    ``section`` must end with 8 zero bytes of padding past its last field.
    """
    gather = (offsets >> 3)[:, None] + np.arange(8, dtype=np.int64)
    words: NDArray[np.uint64] = np.ascontiguousarray(section[gather]).view("<u8").reshape(-1)
    shifted = words >> (offsets & 7).astype(np.uint64)
    field: NDArray[np.uint64] = np.bitwise_and(shifted, np.uint64((1 << width) - 1))
    return field


# --- encoder -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Block:
    """One planned block: voxels ``start .. start + length - 1`` (global indices)."""

    start: int
    length: int
    mode: int
    e0: tuple[int, int, int]
    e1: tuple[int, int, int]
    weights: NDArray[np.uint64]


def encode(colors: NDArray[np.uint8], max_error: int) -> bytes:
    """The colour stream of ``colors``.

    Args:
        colors: (n, 3) uint8 sRGB, one row a voxel, in the DAG's depth-first voxel order.
        max_error: ``E``, 0..255: every channel of every decoded colour is within ``E``
            of the input (0: lossless).

    Returns:
        The stream (layout in the module docstring).

    Raises:
        ValueError: ``colors`` is not (n, 3) uint8, or ``max_error`` is out of range.
    """
    rgb = _checked_colors(colors)
    if isinstance(max_error, bool) or not isinstance(max_error, int | np.integer):
        raise ValueError(f"max_error must be an integer, not {type(max_error).__name__}")
    if not 0 <= int(max_error) <= 255:
        raise ValueError(f"max_error must be 0..255, not {max_error}")
    values = rgb.astype(np.int64)
    size = 1 << CHUNK_LOG2
    blocks: list[_Block] = []
    for lo in range(0, len(values), size):
        blocks.extend(_plan_chunk(values, lo, min(lo + size, len(values)), int(max_error)))
    return _serialize(len(values), int(max_error), blocks)


def _checked_colors(colors: NDArray[np.uint8]) -> NDArray[np.uint8]:
    rgb = np.asarray(colors)
    if rgb.dtype != np.uint8 or rgb.ndim != 2 or rgb.shape[1] != 3:
        raise ValueError(f"colors must be an (n, 3) uint8 array, not {rgb.dtype} {rgb.shape}")
    return rgb


def _plan_chunk(values: NDArray[np.int64], lo: int, hi: int, error: int) -> list[_Block]:
    """Greedy blocks of voxels ``lo .. hi - 1``: at each voxel the block of fewest bits a
    voxel, unless a raw run (24 bits a voxel) is cheaper; raw voxels gather into one block."""
    rbits = record_bits(CHUNK_LOG2)
    blocks: list[_Block] = []
    raw_from: int | None = None
    step = 1
    pos = lo
    while pos < hi:
        block = _best_block(values, pos, hi, error)
        header = rbits if raw_from is None else 2 * rbits
        if header + block.length * block.mode < RAW_BITS * block.length:
            if raw_from is not None:
                blocks.append(_raw_block(values, raw_from, pos))
                raw_from = None
            blocks.append(block)
            pos += block.length
            step = 1
        else:
            raw_from = pos if raw_from is None else raw_from
            pos = min(hi, pos + step)  # noisy runs are skipped over in growing steps
            step = min(2 * step, 16)
    if raw_from is not None:
        blocks.append(_raw_block(values, raw_from, hi))
    return blocks


def _raw_block(values: NDArray[np.int64], lo: int, hi: int) -> _Block:
    rgb = values[lo:hi].astype(np.uint64)
    packed = rgb[:, 0] | rgb[:, 1] << np.uint64(8) | rgb[:, 2] << np.uint64(16)
    return _Block(lo, hi - lo, RAW_MODE, (0, 0, 0), (0, 0, 0), packed)


def _best_block(values: NDArray[np.int64], pos: int, hi: int, error: int) -> _Block:
    """The lerp block from ``pos`` (not past ``hi``) of fewest bits a voxel."""
    rbits = record_bits(CHUNK_LOG2)
    fitter = _Fitter(values, pos, hi, error)
    best = fitter.longest(0, 1)
    hint = best.length
    for bits in range(1, MAX_LERP_BITS + 1):
        if bits + rbits / fitter.limit >= (rbits + best.length * best.mode) / best.length:
            break  # b bits a voxel cannot beat the best so far, nor can b + 1
        block = fitter.longest(bits, hint)
        hint = block.length
        if (rbits + block.length * bits) / block.length < (
            rbits + best.length * best.mode
        ) / best.length:
            best = block
    return best


_Fit = tuple[tuple[int, int, int], tuple[int, int, int], NDArray[np.uint64]]
_Pair = tuple[NDArray[np.int64], NDArray[np.int64]]


class _Fitter:
    """Fits of the blocks that start at voxel ``pos`` (not past ``hi``) within ``error``;
    the endpoint candidates of each length are computed once for every weight width."""

    def __init__(self, values: NDArray[np.int64], pos: int, hi: int, error: int) -> None:
        self.values, self.pos, self.limit, self.error = values, pos, hi - pos, error
        self._pairs: dict[int, list[_Pair]] = {}

    def longest(self, bits: int, hint: int) -> _Block:
        """The longest ``bits``-bit block: a galloping search (lengths ``hint``, twice
        that, ... until one fails, then bisection), from 1 if ``hint`` fails."""
        good = self.fit(1, bits)
        assert good is not None  # one voxel always fits: e0 is its colour
        good_length, bad_length = 1, self.limit + 1
        if hint > 1:
            fit = self.fit(hint, bits)
            if fit is None:
                bad_length = hint
            else:
                good, good_length = fit, hint
        length = min(2 * good_length, self.limit)
        while good_length < length < bad_length:
            fit = self.fit(length, bits)
            if fit is None:
                bad_length = length
                break
            good, good_length = fit, length
            length = min(2 * length, self.limit)
        while bad_length - good_length > 1:
            middle = (good_length + bad_length) // 2
            fit = self.fit(middle, bits)
            if fit is None:
                bad_length = middle
            else:
                good, good_length = fit, middle
        e0, e1, weights = good
        return _Block(self.pos, good_length, bits, e0, e1, weights)

    def fit(self, length: int, bits: int) -> _Fit | None:
        """Endpoints and weights that decode the first ``length`` colours within the
        error, ``bits`` bits a weight; ``None`` when none were found."""
        block = self.values[self.pos : self.pos + length]
        if bits == 0:
            low, high = block.min(axis=0), block.max(axis=0)
            if int((high - low).max()) > 2 * self.error:
                return None
            colour = _as_rgb((low + high) // 2)
            return colour, colour, np.zeros(0, dtype=np.uint64)
        if length not in self._pairs:
            self._pairs[length] = _endpoint_candidates(block, self.error)
        for e0, e1 in self._pairs[length]:
            weights = _weights(block, e0, e1, bits, self.error)
            if weights is not None:
                return _as_rgb(e0), _as_rgb(e1), weights
        return None


def _as_rgb(colour: NDArray[np.int64]) -> tuple[int, int, int]:
    return int(colour[0]), int(colour[1]), int(colour[2])


def _endpoint_candidates(block: NDArray[np.int64], error: int) -> list[_Pair]:
    """Endpoint pairs to try: the colours of the extreme projections on the principal
    axis (exact, for lossless), and the ends of the principal line through the mean."""
    mean = block.mean(axis=0)
    centred = block - mean
    if len(block) < 2 or not centred.any():
        return [(block[0], block[0])]
    _, vectors = np.linalg.eigh(centred.T @ centred)
    axis = vectors[:, -1]
    t = centred @ axis
    low, high = int(np.argmin(t)), int(np.argmax(t))
    candidates = [(block[low], block[high])]
    if error > 0:
        ends = np.rint(mean + np.outer([t[low], t[high]], axis))
        ends = np.minimum(np.maximum(ends, 0), 255).astype(np.int64)
        candidates.append((ends[0], ends[1]))
    return candidates


def _weights(
    block: NDArray[np.int64], e0: NDArray[np.int64], e1: NDArray[np.int64], bits: int, error: int
) -> NDArray[np.uint64] | None:
    """Per voxel the weight of least error near its projection; ``None`` if one is off."""
    d = (1 << bits) - 1
    levels = lerp_levels(e0, e1, bits)
    span = e1 - e0
    norm = int(span @ span)
    t = (block - e0) @ span * (d / norm) if norm else np.zeros(len(block))
    near = np.floor(t).astype(np.int64)[:, None] + _NEAR
    near = np.minimum(np.maximum(near, 0), d)
    errors = np.abs(block[:, None, :] - levels[near]).max(axis=2)
    choice = errors.argmin(axis=1)
    rows = np.arange(len(block))
    if int(errors[rows, choice].max()) > error:
        return None
    chosen: NDArray[np.uint64] = near[rows, choice].astype(np.uint64)
    return chosen


def _serialize(count: int, error: int, blocks: list[_Block]) -> bytes:
    """The stream of ``blocks`` (in order, covering voxels ``0 .. count - 1``)."""
    k = CHUNK_LOG2
    chunk_of = np.array([b.start >> k for b in blocks], dtype=np.int64)
    modes = np.array([b.mode for b in blocks], dtype=np.int64)
    lengths = np.array([b.length for b in blocks], dtype=np.int64)
    block_bits = lengths * _mode_bits(modes)
    offsets = np.cumsum(block_bits) - block_bits
    chunks = -(-count // (1 << k))
    first = np.searchsorted(chunk_of, np.arange(chunks + 1), side="left").astype("<u8")
    base = offsets[first[:-1].astype(np.int64)] if chunks else np.zeros(0, np.int64)
    starts = np.array([b.start for b in blocks], dtype=np.int64) - (chunk_of << k)
    ends = np.array([b.e0 + b.e1 for b in blocks], dtype=np.int64).reshape(-1, 6)
    fields = np.column_stack([starts, offsets - base[chunk_of], modes, ends]).astype(np.uint64)
    widths = np.broadcast_to(np.array([k, k + 5, 4] + [8] * 6, np.int64), fields.shape)
    weights = [b.weights for b in blocks]
    weight_values = np.concatenate(weights) if weights else np.zeros(0, np.uint64)
    weight_widths = np.repeat(_mode_bits(modes), [w.size for w in weights])
    header = MAGIC + bytes([VERSION, k, error, 0])
    header += np.array([count, len(blocks), int(block_bits.sum())], dtype="<u8").tobytes()
    return b"".join(
        [
            header,
            first.tobytes(),
            base.astype("<u8").tobytes(),
            _pack_bits(fields.reshape(-1), widths.reshape(-1)),
            _pack_bits(weight_values, weight_widths.astype(np.int64)),
        ]
    )


# --- decoder -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ColorStream:
    """A parsed and checked colour stream; :meth:`colors_at` reads colours at random.

    Attributes:
        count: ``n``, voxels.
        max_error: ``E``, the bound the encoder guaranteed.
        chunk_log2: ``k``.
        starts: (m,) int64, each block's first voxel (global index), increasing.
        modes: (m,) int64, each block's mode (0..8: weight bits; 9: raw).
        endpoints: (m, 2, 3) int64, ``e0`` and ``e1`` of each block.
        weight_offsets: (m,) int64, each block's first weight bit in ``weights``.
        weights: the weight section and 8 bytes of zero padding, uint8.
    """

    count: int
    max_error: int
    chunk_log2: int
    starts: NDArray[np.int64]
    modes: NDArray[np.int64]
    endpoints: NDArray[np.int64]
    weight_offsets: NDArray[np.int64]
    weights: NDArray[np.uint8]

    @property
    def blocks(self) -> int:
        return int(self.starts.size)

    @classmethod
    def parse(cls, data: bytes) -> ColorStream:
        """Read and check ``data``.

        Raises:
            FormatError: ``data`` breaks the layout of the module docstring.
        """
        count, blocks, weight_bits, k, error = _parse_header(data)
        return _parse_body(data, count, blocks, weight_bits, k, error)

    def colors_at(self, indices: NDArray[np.int64]) -> NDArray[np.uint8]:
        """(len(indices), 3) uint8: the colour of each voxel index (``O(log m)`` each).

        Raises:
            ValueError: an index is not in ``0 .. count - 1`` (the first such is named).
        """
        where = np.asarray(indices, dtype=np.int64).reshape(-1)
        bad = np.flatnonzero((where < 0) | (where >= self.count))
        if bad.size:
            raise ValueError(
                f"voxel index {int(where[bad[0]])} is out of range: the stream holds "
                f"{self.count} colours"
            )
        out = np.empty((where.size, 3), dtype=np.uint8)
        for lo in range(0, where.size, _BATCH):
            out[lo : lo + _BATCH] = self._colors_of(where[lo : lo + _BATCH])
        return out

    def _colors_of(self, where: NDArray[np.int64]) -> NDArray[np.uint8]:
        block = np.searchsorted(self.starts, where, side="right") - 1
        modes = self.modes[block]
        bits = _mode_bits(modes)
        at = self.weight_offsets[block] + (where - self.starts[block]) * bits
        fields = _read_bits(self.weights, at, RAW_BITS)
        fields &= (np.uint64(1) << bits.astype(np.uint64)) - np.uint64(1)
        weight = fields.astype(np.int64)[:, None]
        e0, e1 = self.endpoints[block, 0], self.endpoints[block, 1]
        d = np.maximum((np.int64(1) << np.minimum(bits, MAX_LERP_BITS)) - 1, 1)[:, None]
        rgb = (e0 * (d - weight) + e1 * weight + (d - 1) // 2) // d
        raw = modes == RAW_MODE
        rgb[raw] = (weight[raw] >> np.array([0, 8, 16])) & 0xFF
        out: NDArray[np.uint8] = rgb.astype(np.uint8)
        return out


def _parse_header(data: bytes) -> tuple[int, int, int, int, int]:
    """``(n, m, W, k, E)`` of a stream whose length matches them exactly."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise FormatError(f"a colour stream is bytes, not {type(data).__name__}")
    if len(data) < HEADER_BYTES:
        raise FormatError(
            f"colour stream of {len(data)} bytes: shorter than its {HEADER_BYTES}-byte header"
        )
    head = bytes(data[:HEADER_BYTES])
    if head[:4] != MAGIC:
        raise FormatError(f"not a colour stream: magic {head[:4]!r}, expected {MAGIC!r}")
    if head[4] != VERSION:
        raise FormatError(f"colour stream version {head[4]}: this reader reads {VERSION}")
    k, error = head[5], head[6]
    if not 1 <= k <= MAX_CHUNK_LOG2 or head[7] != 0:
        raise FormatError(f"colour stream header: chunk_log2 {k} (1..12), reserved {head[7]}")
    count, blocks, weight_bits = (int(v) for v in np.frombuffer(head[8:32], dtype="<u8"))
    chunks = -(-count // (1 << k))
    if not chunks <= blocks <= count or weight_bits > RAW_BITS * count:
        raise FormatError(
            f"colour stream header: {count} voxels in {blocks} blocks of {weight_bits} "
            f"weight bits is inconsistent"
        )
    expected = _stream_bytes(chunks, blocks, weight_bits, k)
    if expected != len(data):
        raise FormatError(
            f"colour stream of {len(data)} bytes: its header ({count} voxels, {blocks} "
            f"blocks, {weight_bits} weight bits) needs exactly {expected}"
        )
    return count, blocks, weight_bits, k, error


def _stream_bytes(chunks: int, blocks: int, weight_bits: int, k: int) -> int:
    tables = 8 * (2 * chunks + 1)
    return HEADER_BYTES + tables + -(-blocks * record_bits(k) // 8) + -(-weight_bits // 8)


def _section(data: bytes, lo: int, bits: int) -> NDArray[np.uint8]:
    """The bit-packed section at byte ``lo`` of ``bits`` bits, plus 8 zero bytes;
    its padding bits must be zero."""
    size = -(-bits // 8)
    section = np.zeros(size + 8, dtype=np.uint8)
    section[:size] = np.frombuffer(data, dtype=np.uint8, count=size, offset=lo)
    if bits % 8 and int(section[size - 1]) >> (bits % 8):
        raise FormatError(f"colour stream: padding bits after bit {bits} of a section are set")
    return section


def _parse_body(
    data: bytes, count: int, blocks: int, weight_bits: int, k: int, error: int
) -> ColorStream:
    chunks = -(-count // (1 << k))
    first = np.frombuffer(data, dtype="<u8", count=chunks + 1, offset=HEADER_BYTES)
    base = np.frombuffer(data, dtype="<u8", count=chunks, offset=HEADER_BYTES + 8 * (chunks + 1))
    first = first.astype(np.int64)  # every value is checked below before any use as index
    if first[0] != 0 or first[-1] != blocks or (chunks and np.diff(first).min() < 1):
        raise FormatError("colour stream: the chunk table's first blocks do not count up to m")
    lo = HEADER_BYTES + 8 * (2 * chunks + 1)
    rbits = record_bits(k)
    records = _section(data, lo, blocks * rbits)
    widths = [k, k + 5, 4] + [8] * 6
    at = np.arange(blocks, dtype=np.int64) * rbits
    fields = []
    for width in widths:
        fields.append(_read_bits(records, at, width).astype(np.int64))
        at = at + width
    chunk_of = np.repeat(np.arange(chunks, dtype=np.int64), np.diff(first))
    starts = (chunk_of << k) + fields[0]
    _check_starts(starts, fields[0], first, count)
    modes = fields[2]
    endpoints = np.stack(fields[3:], axis=1).reshape(-1, 2, 3)
    _check_modes(modes, endpoints)
    offsets = _check_offsets(starts, modes, count, chunk_of, fields[1], base, first)
    if offsets[-1] != weight_bits:
        raise FormatError(
            f"colour stream: the blocks need {offsets[-1]} weight bits, the header says "
            f"{weight_bits}"
        )
    weights = _section(data, lo + -(-blocks * rbits // 8), weight_bits)
    return ColorStream(count, error, k, starts, modes, endpoints, offsets[:-1], weights)


def _check_starts(
    starts: NDArray[np.int64], local: NDArray[np.int64], first: NDArray[np.int64], count: int
) -> None:
    if starts.size == 0:
        return
    if np.any(local[first[:-1]] != 0):
        raise FormatError("colour stream: a chunk's first block does not start at its start")
    if np.any(np.diff(starts) <= 0) or int(starts[-1]) >= count:
        raise FormatError("colour stream: block starts do not increase within the voxels")


def _check_modes(modes: NDArray[np.int64], endpoints: NDArray[np.int64]) -> None:
    bad = np.flatnonzero(modes > RAW_MODE)
    if bad.size:
        raise FormatError(f"colour stream: block {int(bad[0])} has invalid mode {modes[bad[0]]}")
    flat = modes == 0
    if np.any(endpoints[flat, 0] != endpoints[flat, 1]):
        raise FormatError("colour stream: a one-colour block has two different endpoints")
    if np.any(endpoints[modes == RAW_MODE] != 0):
        raise FormatError("colour stream: a raw block has non-zero endpoints")


def _check_offsets(
    starts: NDArray[np.int64],
    modes: NDArray[np.int64],
    count: int,
    chunk_of: NDArray[np.int64],
    local_offsets: NDArray[np.int64],
    base: NDArray[np.uint64],
    first: NDArray[np.int64],
) -> NDArray[np.int64]:
    """(m + 1,) int64: each block's first weight bit and the total, checked against the
    records' offsets and the chunk table's bases (weights must be contiguous)."""
    lengths = np.diff(np.append(starts, count))
    offsets = np.zeros(starts.size + 1, dtype=np.int64)
    np.cumsum(lengths * _mode_bits(modes), out=offsets[1:])
    if base.size and np.any(base.astype(np.int64) != offsets[first[:-1]]):
        raise FormatError("colour stream: a chunk's weight base is not where its weights begin")
    if np.any(offsets[:-1] - offsets[first[chunk_of]] != local_offsets):
        raise FormatError("colour stream: a block's weight offset is not where its weights begin")
    return offsets


def decode(data: bytes) -> NDArray[np.uint8]:
    """(n, 3) uint8: every colour of the stream ``data``, in voxel order.

    Raises:
        FormatError: ``data`` is not a valid colour stream.
    """
    stream = ColorStream.parse(data)
    return stream.colors_at(np.arange(stream.count, dtype=np.int64))


def decode_at(data: bytes, indices: NDArray[np.int64]) -> NDArray[np.uint8]:
    """(len(indices), 3) uint8: the colours of the voxels ``indices`` of the stream ``data``.

    Raises:
        FormatError: ``data`` is not a valid colour stream.
        ValueError: an index is out of range.
    """
    return ColorStream.parse(data).colors_at(indices)


@dataclass(frozen=True)
class ColorStats:
    """Size and accuracy of one colour stream.

    Attributes:
        count: voxels.
        bytes: the stream's length in bytes.
        bits_per_voxel: ``8 * bytes / count`` (0 for no voxels).
        max_error: the largest channel difference between decoded and input colours.
        blocks: blocks in the stream.
    """

    count: int
    bytes: int
    bits_per_voxel: float
    max_error: int
    blocks: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "bytes": self.bytes,
            "bits_per_voxel": self.bits_per_voxel,
            "max_error": self.max_error,
            "blocks": self.blocks,
        }


def measure(colors: NDArray[np.uint8], data: bytes) -> ColorStats:
    """The :class:`ColorStats` of the stream ``data`` encoded from ``colors`` (n, 3) uint8.

    Raises:
        FormatError: ``data`` is not a valid colour stream.
        ValueError: ``data`` does not hold ``len(colors)`` colours.
    """
    rgb = _checked_colors(colors)
    stream = ColorStream.parse(data)
    if stream.count != len(rgb):
        raise ValueError(f"the stream holds {stream.count} colours, not {len(rgb)}")
    decoded = stream.colors_at(np.arange(stream.count, dtype=np.int64))
    diff = np.abs(decoded.astype(np.int16) - rgb.astype(np.int16))
    return ColorStats(
        count=stream.count,
        bytes=len(data),
        bits_per_voxel=8 * len(data) / stream.count if stream.count else 0.0,
        max_error=int(diff.max()) if diff.size else 0,
        blocks=stream.blocks,
    )
