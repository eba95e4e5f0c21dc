"""The node table of one DAG level on the OpenCL device (``opencl/svdag_opencl/nodetable.cl``).

The same contract as :class:`svdag_service.builder.reduce.NodeTable` (which stays the
plain-numpy reference): :meth:`DeviceNodeTable.insert` maps a batch of keys to
dense ids, adding the new ones, and equal keys get equal ids. A work-item probes
:data:`PROBE_GROUP` keys (hash, compare whole keys, claim an empty slot with an
atomic compare-and-swap; the group's first reads issued together so that their
cache misses overlap); ``publish`` gives each winning claim the next id and
``resolve`` hands every key its id. The keys stay on the device until
:attr:`rows` is read.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import EMPTY_SLOT
from svdag_opencl.device import Device

_LOCAL = 64
PROBE_GROUP = 16
"""Keys one work-item of the ``probe`` kernel looks up together (their memory waits
overlap): 16 measured 1.5-2.5x faster than one on PoCL's CPU device."""


def _launch(n: int) -> tuple[tuple[int], tuple[int]]:
    return (max((n + _LOCAL - 1) // _LOCAL * _LOCAL, _LOCAL),), (_LOCAL,)


def _overcommits() -> bool:
    """Whether this system lets a process reserve address space beyond what it commits
    (Linux unless ``vm.overcommit_memory`` is 2, strict accounting)."""
    try:
        with open("/proc/sys/vm/overcommit_memory") as f:
            return f.read().strip() != "2"
    except OSError:
        return False


class DeviceNodeTable:
    """Distinct keys of ``width`` uint32 words, each with a dense id (insertion order).

    The hash slots grow by doubling (load at most 1/2) and are rebuilt from the rows
    when they do. On a device whose buffers live in host memory (PoCL's CPU device)
    the rows are one buffer reserved at the device's largest allocation: its pages
    are committed only as rows are written, so the rows are never copied to grow and
    take ``count * 4 * width`` bytes, not a power of two above it. Elsewhere (other
    devices, or a system with strict overcommit accounting) the rows grow with the
    slots (copied, old and new side by side for a moment).

    Args:
        device: the OpenCL device.
        width: words per key (2 for leaves, 8 for interior nodes).
        capacity: ids to make room for at first.
    """

    def __init__(self, device: Device, width: int, capacity: int = 1 << 14) -> None:
        self.device = device
        self.width = width
        self.count = 0
        options = (f"-DWIDTH={width}", f"-DPROBE_GROUP={PROBE_GROUP}")
        self._probe = device.kernel("nodetable", "probe", options)
        self._publish = device.kernel("nodetable", "publish", options)
        self._resolve = device.kernel("nodetable", "resolve", options)
        self._reinsert = device.kernel("nodetable", "reinsert", options)
        self._count = cl.Buffer(device.context, cl.mem_flags.READ_WRITE, 4)
        cl.enqueue_fill_buffer(device.queue, self._count, np.zeros(1, np.uint32), 0, 4)
        # Ids are int32 in the slots; the capacity is a power of two that one buffer holds.
        fits = min(device.max_alloc_bytes // (4 * width), 1 << 30)
        self._max_ids = 1 << (fits.bit_length() - 1)
        self._reserved = device.host_memory and _overcommits()
        self._scratch_words = 0
        self._scratch_bufs: list[Any] = []
        self._capacity = 0
        self._rows: Any = None
        self._slots: Any = None
        if self._reserved:
            self._rows = cl.Buffer(
                device.context, cl.mem_flags.READ_WRITE, 4 * width * self._max_ids
            )
        self._allocate(capacity)

    @property
    def nbytes(self) -> int:
        """Bytes of the table's device buffers (the rows in use where they are reserved)."""
        rows = self.count if self._reserved else self._capacity
        return rows * 4 * self.width + self._capacity * 8

    @property
    def rows(self) -> NDArray[np.uint32]:
        """(count, width) uint32: the key of each id.

        Where buffers live in host memory this maps the rows (no copy; the array keeps
        the buffer alive), elsewhere it copies them from the device.
        """
        if self.count == 0:
            return np.empty((0, self.width), dtype=np.uint32)
        if self._reserved:
            mapped: Any = cl.enqueue_map_buffer(
                self.device.queue, self._rows, cl.map_flags.READ, 0,
                (self.count, self.width), np.dtype(np.uint32), is_blocking=True,
            )  # fmt: skip
            rows: NDArray[np.uint32] = mapped[0]
            return rows
        out = np.empty((self.count, self.width), dtype=np.uint32)
        cl.enqueue_copy(self.device.queue, out, self._rows)
        return out

    def _allocate(self, capacity: int) -> None:
        """Make room for ``capacity`` ids (2 * capacity slots) and re-place the keys."""
        ctx, queue = self.device.context, self.device.queue
        rows = self._rows
        if not self._reserved:
            rows = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * self.width * capacity)
            if self.count:
                cl.enqueue_copy(queue, rows, self._rows, byte_count=4 * self.width * self.count)
        self._slots = None  # the old slots go before the new ones are filled
        slots = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * 2 * capacity)
        cl.enqueue_fill_buffer(queue, slots, np.full(1, EMPTY_SLOT, np.int32), 0, 4 * 2 * capacity)
        if self.count:
            self._reinsert(
                queue, *_launch(self.count), slots, np.uint32(2 * capacity - 1), rows,
                np.uint32(self.count),
            )  # fmt: skip
        self._rows, self._slots, self._capacity = rows, slots, capacity

    def _scratch(self, m: int) -> list[Any]:
        """Three device buffers of at least ``m`` words for a batch (kept for the next)."""
        if m > self._scratch_words:
            self._scratch_words = max(m, 2 * self._scratch_words)
            ctx = self.device.context
            self._scratch_bufs = [
                cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * self._scratch_words) for _ in range(3)
            ]
        return self._scratch_bufs

    def insert(self, keys: NDArray[np.uint32]) -> NDArray[np.int32]:
        """Ids of (m, width) keys, adding the new ones: (m,) int32."""
        m = int(keys.shape[0])
        if m == 0:
            return np.zeros(0, dtype=np.int32)
        if self.count + m > self._capacity:
            if self.count + m > self._max_ids:
                raise MemoryError(
                    f"a DAG level would hold up to {self.count + m:,} nodes; the device's "
                    f"largest buffer holds {self._max_ids:,}"
                )
            capacity = self._capacity
            while capacity < self.count + m:
                capacity *= 2
            self._allocate(capacity)
        queue = self.device.queue
        mf = cl.mem_flags
        batch = np.ascontiguousarray(keys, dtype=np.uint32)
        result_buf, where_buf, new_buf = self._scratch(m)
        # The device reads the keys and writes the ids in the host arrays themselves
        # where it can (a CPU device); mapping the ids afterwards makes them visible.
        ids = np.empty(m, dtype=np.int32)
        batch_buf = cl.Buffer(self.device.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=batch)
        ids_buf = cl.Buffer(self.device.context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=ids)
        launch = _launch(m)
        groups = _launch((m + PROBE_GROUP - 1) // PROBE_GROUP)
        self._probe(
            queue, *groups, self._slots, np.uint32(2 * self._capacity - 1), self._rows,
            batch_buf, np.uint32(m), result_buf, where_buf,
        )  # fmt: skip
        self._publish(
            queue, *launch, self._slots, self._rows, batch_buf, result_buf, where_buf, new_buf,
            self._count, np.uint32(m),
        )  # fmt: skip
        self._resolve(queue, *launch, result_buf, new_buf, ids_buf, np.uint32(m))
        mapped, _ = cl.enqueue_map_buffer(queue, ids_buf, cl.map_flags.READ, 0, (m,), ids.dtype)
        mapped.base.release(queue)
        count = np.empty(1, dtype=np.uint32)
        cl.enqueue_copy(queue, count, self._count)
        self.count = int(count[0])
        return ids
