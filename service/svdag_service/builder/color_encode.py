"""The builder's colour encoder: per-voxel colours, in pieces, to an SVCC stream, on OpenCL.

The stream's layout is :mod:`svdag.colors`'s (its module docstring); :func:`svdag.colors.decode`
reads what :class:`ColorEncoder` writes. Colours arrive in the DAG's depth-first voxel order,
in pieces of any size. A chunk of ``S = 2^CHUNK_LOG2`` voxels is encoded on its own (its
blocks depend on its voxels only), so the encoder keeps at most a batch of chunks of
colours: each full batch goes to ``opencl/svdag_opencl/color_encode.cl`` (one work-item a
chunk: the cheapest cut of the chunk into blocks over a graph of candidate blocks, in
integer arithmetic; its comments say how), and its chunks' bit-packed records and weights
are appended to the stream's two sections.
Memory: the stream so far plus one batch (:data:`BATCH_CHUNKS` chunks and their output
rows). The stream depends on the colours only, not on how they were cut into pieces.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.device import Device

from svdag import colors

__all__ = ["BATCH_CHUNKS", "ColorEncoder"]

CHUNK_LOG2 = colors.CHUNK_LOG2
CHUNK = 1 << CHUNK_LOG2
RECORD_BITS = colors.record_bits(CHUNK_LOG2)
RECORD_WORDS = (CHUNK * RECORD_BITS + 31) // 32
"""32-bit words of a chunk's record row (every voxel its own block, at most)."""
WEIGHT_WORDS = (CHUNK * colors.RAW_BITS + 31) // 32
"""32-bit words of a chunk's weight row (every voxel raw, at most)."""
BATCH_CHUNKS = 32
"""Chunks a kernel launch encodes (128 Ki voxels; about 0.6 MiB of scratch a chunk)."""
_OPTIONS = (f"-DCHUNK_LOG2={CHUNK_LOG2}",)


def chain_modes(max_error: int) -> int:
    """The weight widths ``b`` the kernel builds chains of for ``max_error`` (bit ``b``):
    low errors gain from more levels, high errors from fewer and longer blocks (the
    figures of ``make bench-colors-codec`` chose them)."""
    if max_error == 0:
        return 0b110
    if max_error <= 3:
        return 0b11110
    return 0b1110


def _scratch_bytes(device: Device) -> int:
    """A chunk's scratch bytes in the kernel; checks the host's row sizes against it."""
    out = np.zeros(3, dtype=np.uint64)
    buffer = cl.Buffer(device.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    layout = cl.Kernel(device.program("color_encode", _OPTIONS), "layout")
    layout(device.queue, (1,), (1,), buffer)
    cl.enqueue_copy(device.queue, out, buffer)
    if (int(out[1]), int(out[2])) != (RECORD_WORDS, WEIGHT_WORDS):
        raise RuntimeError(f"color_encode.cl's row sizes {out[1:]} are not the host's")
    return int(out[0])


def _checked_error(max_error: int) -> int:
    if isinstance(max_error, bool) or not isinstance(max_error, int | np.integer):
        raise ValueError(f"max_error must be an integer, not {type(max_error).__name__}")
    if not 0 <= int(max_error) <= 255:
        raise ValueError(f"max_error must be 0..255, not {max_error}")
    return int(max_error)


class ColorEncoder:
    """Encodes colours given in pieces into one SVCC stream.

    Args:
        max_error: ``E``, 0..255: every channel of every decoded colour is within ``E`` of
            its input (0: lossless).
        device: the OpenCL device (this process's by default, opened at the first batch).
        batch_chunks: chunks of ``S`` voxels a kernel launch encodes, >= 1.

    Raises:
        ValueError: ``max_error`` is not an integer in 0..255, or ``batch_chunks`` < 1.
    """

    def __init__(
        self, max_error: int, *, device: Device | None = None, batch_chunks: int = BATCH_CHUNKS
    ) -> None:
        if batch_chunks < 1:
            raise ValueError(f"batch_chunks must be at least 1, not {batch_chunks}")
        self._error = _checked_error(max_error)
        self._device = device
        self._kernel: _ChunkKernel | None = None
        self._pending = np.empty((batch_chunks * CHUNK, 3), dtype=np.uint8)
        self._held = 0
        self._count = 0
        self._seconds = 0.0
        self._records = _BitSink()
        self._weights = _BitSink()
        self._blocks: list[NDArray[np.int64]] = []  # per chunk: blocks, weight bits
        self._finished = False

    @property
    def count(self) -> int:
        """Colours added so far."""
        return self._count

    @property
    def encode_seconds(self) -> float:
        """Seconds spent encoding so far (in :meth:`add` and :meth:`finish`; the first
        batch includes opening the device and building the kernel, if not yet done)."""
        return self._seconds

    def add(self, colors: NDArray[np.uint8]) -> None:
        """Append ``colors``, (k, 3) uint8 sRGB, the next ``k`` voxels in depth-first order;
        every full batch of chunks is encoded now.

        Raises:
            ValueError: ``colors`` is not (k, 3) uint8, or the stream is finished.
        """
        rgb = np.asarray(colors)
        if rgb.dtype != np.uint8 or rgb.ndim != 2 or rgb.shape[1] != 3:
            raise ValueError(f"colors must be a (k, 3) uint8 array, not {rgb.dtype} {rgb.shape}")
        if self._finished:
            raise ValueError("the colour stream is already finished")
        start = time.perf_counter()
        room = len(self._pending)
        taken = 0
        while taken < len(rgb):
            step = min(room - self._held, len(rgb) - taken)
            self._pending[self._held : self._held + step] = rgb[taken : taken + step]
            self._held += step
            taken += step
            if self._held == room:
                self._encode_pending()
        self._count += len(rgb)
        self._seconds += time.perf_counter() - start

    def finish(self) -> bytes:
        """The SVCC stream of every colour added (once).

        Raises:
            ValueError: the stream is already finished.
        """
        if self._finished:
            raise ValueError("the colour stream is already finished")
        start = time.perf_counter()
        self._finished = True
        if self._held:
            self._encode_pending()
        self._pending = np.empty((0, 3), dtype=np.uint8)
        data = self._assemble()
        self._seconds += time.perf_counter() - start
        return data

    def _encode_pending(self) -> None:
        rgb = self._pending[: self._held]
        out = _uniform_batch(rgb)
        if out is None:
            if self._kernel is None:
                self._kernel = _ChunkKernel(self._device, len(self._pending) // CHUNK)
            out = self._kernel.run(rgb, self._error)
        self._records.append(out.records, out.blocks * RECORD_BITS)
        self._weights.append(out.weights, out.weight_bits)
        self._blocks.append(np.stack([out.blocks, out.weight_bits], axis=1))
        self._held = 0

    def _assemble(self) -> bytes:
        """Header, chunk tables and the two sections (colors.py's layout)."""
        sizes = np.concatenate(self._blocks) if self._blocks else np.zeros((0, 2), np.int64)
        self._blocks = []
        first = np.zeros(len(sizes) + 1, dtype="<u8")
        np.cumsum(sizes[:, 0], out=first[1:])
        base = np.zeros(len(sizes) + 1, dtype="<u8")
        np.cumsum(sizes[:, 1], out=base[1:])
        head = colors.MAGIC + bytes([colors.VERSION, CHUNK_LOG2, self._error, 0])
        head += np.array([self._count, first[-1], base[-1]], dtype="<u8").tobytes()
        return b"".join(
            [head, first.tobytes(), base[:-1].tobytes(), self._records.take(), self._weights.take()]
        )


class _BitSink:
    """A bit-packed section (LSB-first) built by appending rows of 32-bit words: whole
    bytes, plus the bits of a last byte not yet complete."""

    def __init__(self) -> None:
        self._bytes = bytearray()
        self._tail = 0  # the incomplete last byte's bits
        self._tail_bits = 0  # how many (0..7)

    def append(self, rows: NDArray[np.uint32], bits: NDArray[np.int64]) -> None:
        """Append the first ``bits[i]`` bits of each row ``rows[i]`` ((c, w) uint32 words,
        LSB-first, the bits past ``bits[i]`` in its last word 0), in order."""
        total = self._tail_bits + int(bits.sum())
        used = (bits + 31) // 32
        offsets = self._tail_bits + np.cumsum(bits) - bits
        keep = np.arange(rows.shape[1]) < used[:, None]
        values = rows[keep].astype(np.uint64)
        at = (offsets[:, None] + 32 * np.arange(rows.shape[1], dtype=np.int64))[keep]
        words = np.zeros(total // 32 + 2, dtype=np.uint64)
        shift = (at & 31).astype(np.uint64)
        np.bitwise_or.at(words, at >> 5, (values << shift) & np.uint64(0xFFFFFFFF))
        np.bitwise_or.at(words, (at >> 5) + 1, values >> (np.uint64(32) - shift))
        words[0] |= np.uint64(self._tail)
        packed = words.astype("<u4").tobytes()
        whole = total // 8
        self._bytes += packed[:whole]
        self._tail_bits = total % 8
        self._tail = packed[whole] if self._tail_bits else 0

    def take(self) -> bytes:
        """The section, its last byte padded with zero bits."""
        if self._tail_bits:
            self._bytes.append(self._tail)
        data = bytes(self._bytes)
        self._bytes = bytearray()
        self._tail = self._tail_bits = 0
        return data


class _BatchOut:
    """One batch's chunks: (c, RECORD_WORDS) and (c, WEIGHT_WORDS) uint32 rows, and per
    chunk its blocks and weight bits, (c,) int64."""

    def __init__(
        self,
        records: NDArray[np.uint32],
        weights: NDArray[np.uint32],
        blocks: NDArray[np.int64],
        weight_bits: NDArray[np.int64],
    ) -> None:
        self.records, self.weights = records, weights
        self.blocks, self.weight_bits = blocks, weight_bits


def _uniform_batch(rgb: NDArray[np.uint8]) -> _BatchOut | None:
    """The rows of a batch of one colour ((n, 3) uint8, n > 0), made here: each chunk one
    one-colour block (what the kernel gives: the cheapest cut); None if the colours differ."""
    if not (rgb == rgb[0]).all():
        return None
    chunks = -(-len(rgb) // CHUNK)
    colour = int(rgb[0, 0]) | int(rgb[0, 1]) << 8 | int(rgb[0, 2]) << 16
    # start 0 (k bits), weight offset 0 (k + 5), mode 0 (4), then e0 and e1 (24 bits each)
    record = (colour | colour << 24) << (2 * CHUNK_LOG2 + 9)
    words = [(record >> (32 * i)) & 0xFFFFFFFF for i in range((RECORD_BITS + 31) // 32)]
    return _BatchOut(
        np.tile(np.array(words, dtype=np.uint32), (chunks, 1)),
        np.zeros((chunks, 1), dtype=np.uint32),
        np.ones(chunks, dtype=np.int64),
        np.zeros(chunks, dtype=np.int64),
    )


class _ChunkKernel:
    """The ``encode_chunks`` kernel and its buffers for up to ``chunks`` chunks."""

    def __init__(self, device: Device | None, chunks: int) -> None:
        if device is None:
            from svdag_opencl.device import get_context

            device = get_context()
        self._device = device
        # a kernel object of its own: encoders in several threads set their arguments apart
        self._kernel = cl.Kernel(device.program("color_encode", _OPTIONS), "encode_chunks")
        ctx, mf = device.context, cl.mem_flags
        scratch = _scratch_bytes(device)
        self._chunks = chunks
        self._rgb = cl.Buffer(ctx, mf.READ_ONLY, 3 * chunks * CHUNK)
        self._records = cl.Buffer(ctx, mf.WRITE_ONLY, 4 * chunks * RECORD_WORDS)
        self._weights = cl.Buffer(ctx, mf.WRITE_ONLY, 4 * chunks * WEIGHT_WORDS)
        self._sizes = cl.Buffer(ctx, mf.WRITE_ONLY, 8 * chunks)
        self._scratch = cl.Buffer(ctx, mf.READ_WRITE, scratch * chunks)

    def run(self, rgb: NDArray[np.uint8], error: int) -> _BatchOut:
        """Encode ``rgb`` ((n, 3) uint8, ``0 < n <= chunks * S``): its chunks' rows."""
        queue = self._device.queue
        chunks = -(-len(rgb) // CHUNK)
        cl.enqueue_copy(queue, self._rgb, np.ascontiguousarray(rgb))
        self._kernel(
            queue, (chunks,), (1,), self._rgb, np.uint32(len(rgb)), np.int32(error),
            np.uint32(chain_modes(error)), self._records, self._weights, self._sizes,
            self._scratch,
        )  # fmt: skip
        sizes = np.empty((chunks, 2), dtype=np.uint32)
        cl.enqueue_copy(queue, sizes, self._sizes)
        records = self._read(self._records, chunks, RECORD_WORDS)
        weights = self._read(self._weights, chunks, WEIGHT_WORDS)
        blocks = sizes[:, 0].astype(np.int64)
        return _BatchOut(records, weights, blocks, sizes[:, 1].astype(np.int64))

    def _read(self, buffer: Any, chunks: int, width: int) -> NDArray[np.uint32]:
        rows = np.empty((chunks, width), dtype=np.uint32)
        cl.enqueue_copy(self._device.queue, rows, buffer)
        return rows
