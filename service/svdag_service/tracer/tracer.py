"""The API process's tracer: DAGs on the OpenCL device, and the threads that trace them.

One :class:`Tracer` per API process (in :class:`~svdag_service.api.deps.Services`,
handed to routes by a dependency). It keeps the device handles of recently traced
DAGs by their ETag, so a hot DAG is neither decoded nor CRC-checked again (the
payload buffers themselves are :mod:`svdag_service.tracer.tracing`'s cache), and a capacity
limiter: tracing runs in worker threads, never on the event loop, at most
``threads`` requests at a time. OpenCL is opened on first use, in the process that
traces (not before uvicorn starts its processes).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import TYPE_CHECKING, Any

import anyio
import numpy as np
from numpy.typing import NDArray

from svdag_service.storage.store import OpenDag
from svdag_service.tracer.view import View

if TYPE_CHECKING:
    from svdag_service.tracer.layout import Box, DeviceDag

DEFAULT_ENTRIES = 8
RayHits = tuple[NDArray[np.float32], NDArray[np.int32], NDArray[np.uint8] | None]
"""``t`` (n,), ``voxel`` (n, 3) and ``color`` (n, 3) or ``None``: :meth:`Tracer.trace_sync`."""


class TracerUnavailable(RuntimeError):
    """This process has no usable OpenCL device (the endpoints answer 503)."""


class Tracer:
    """Traces rays through and renders stored DAGs, off the event loop.

    Args:
        threads: requests traced at once (each launch uses every core of the device).
        entries: device handles kept, least recently used dropped first.
        platform: the OpenCL platform to trace on (the settings' ``opencl_platform``;
            see :func:`svdag_opencl.device.configure`), ``None``: PoCL, or what this
            process configured.
    """

    def __init__(
        self, threads: int = 2, entries: int = DEFAULT_ENTRIES, platform: str | None = None
    ) -> None:
        if platform is not None:
            from svdag_opencl.device import configure

            configure(platform)  # (opens nothing: OpenCL opens on first use)
        self.limiter = anyio.CapacityLimiter(threads)
        self.entries = entries
        self._dags: OrderedDict[str, DeviceDag] = OrderedDict()
        self._boxes: OrderedDict[str, Box] = OrderedDict()  # of DAGs not on the device
        self._lock = threading.Lock()
        self.uploads = 0

    def device_dag(self, dag: OpenDag) -> DeviceDag:
        """The device handle of an open stored DAG (uploaded unless cached); in a thread.

        Raises:
            TracerUnavailable: no OpenCL device.
        """
        from svdag_opencl.device import OpenCLUnavailable

        from svdag_service.tracer import tracing as trace

        key = dag.stored.etag
        with self._lock:
            handle = self._dags.get(key)
            if handle is not None:
                self._dags.move_to_end(key)
                return handle
        try:
            handle = trace.load_dag(dag.view, trusted=True)  # built by the workers
        except OpenCLUnavailable as exc:
            raise TracerUnavailable(str(exc)) from None
        with self._lock:
            self.uploads += 1
            self._dags[key] = handle
            while len(self._dags) > self.entries:
                self._dags.popitem(last=False)
        return handle

    def box(self, dag: OpenDag) -> Box:
        """The box of the set voxels of an open stored DAG (blocking; no OpenCL device
        needed): the uploaded DAG's when it is on the device, else computed from the
        file's payload (:func:`~svdag_service.tracer.layout.occupied_box`) and kept."""
        from svdag import format as svdag_format
        from svdag_service.tracer.layout import occupied_box

        key = dag.stored.etag
        with self._lock:
            handle = self._dags.get(key)
            box = handle.box if handle is not None else self._boxes.get(key)
        if box is not None:
            return box
        f = svdag_format.decode(dag.view, check_crc=False)  # stored: checked on the way in
        box = occupied_box(f.words, int(f.header["depth"]))
        with self._lock:
            self._boxes[key] = box
            while len(self._boxes) > 4 * self.entries:
                self._boxes.popitem(last=False)
        return box

    def trace_sync(self, dag: OpenDag, origins: NDArray[Any], directions: NDArray[Any]) -> RayHits:
        """First hits of rays in mesh coordinates (blocking; see :func:`trace.trace`), and
        their voxels' colours when the DAG has colours.

        Args:
            dag: the stored DAG, held by the caller.
            origins: (n, 3) mesh coordinates.
            directions: (n, 3) mesh units per unit of ``t``.

        Returns:
            ``t`` (n,) float32 (``inf`` for a miss), ``voxel`` (n, 3) int32 (``-1``) and
            ``color`` (n, 3) uint8 sRGB (0 for a miss; ``None`` without colours).
        """
        from svdag_service.tracer import tracing as trace

        handle = self.device_dag(dag)
        hits = trace.trace(handle, origins, directions, colors=handle.has_colors)
        return hits.t, hits.voxel, hits.color

    def render_sync(self, dag: OpenDag, view: View) -> bytes:
        """A PNG of the DAG (blocking; see :func:`svdag_service.tracer.render.render_png`)."""
        from svdag_service.tracer import render

        return render.render_png(self.device_dag(dag), view)

    async def trace(self, dag: OpenDag, origins: NDArray[Any], directions: NDArray[Any]) -> RayHits:
        """:meth:`trace_sync` in a worker thread (at most ``threads`` at once)."""
        return await anyio.to_thread.run_sync(
            self.trace_sync, dag, origins, directions, limiter=self.limiter
        )

    async def render(self, dag: OpenDag, view: View) -> bytes:
        """:meth:`render_sync` in a worker thread (at most ``threads`` at once)."""
        return await anyio.to_thread.run_sync(self.render_sync, dag, view, limiter=self.limiter)

    def clear(self) -> None:
        """Forget the device handles (the process is shutting down)."""
        with self._lock:
            self._dags.clear()
            self._boxes.clear()
