"""Canonical forms of interior nodes under the cube's mirrors on the OpenCL device
(``opencl/svdag_opencl/canonical.cl``, one node a work-item): the same keys, mirrors
and invariance groups as :func:`svdag.symmetric.canonical_interior` (the numpy
reference), for :func:`svdag_service.builder.symmetry.reduce_symmetric`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.device import Device

from svdag.nodes import popcount8
from svdag.symmetric import Canonical

_LOCAL = 64


class LevelForms:
    """The canonical forms of the nodes of one level, slice by slice, whose children
    are the nodes of a level below with the invariance groups ``groups_below``
    ((m,) uint8, uploaded once).

    Args:
        device: the OpenCL device.
        groups_below: the level below's stored nodes' groups.
    """

    def __init__(self, device: Device, groups_below: NDArray[np.uint8]) -> None:
        self.device = device
        self._kernel = device.kernel("canonical", "canonical_forms")
        groups = np.ascontiguousarray(groups_below, dtype=np.uint8)
        self._groups = self._upload(groups if groups.size else np.zeros(1, np.uint8))

    def _upload(self, host: NDArray[Any]) -> Any:
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(self.device.context, flags, hostbuf=host)

    def __call__(
        self,
        masks: NDArray[np.uint8],
        children: NDArray[np.integer[Any]],
        transforms: NDArray[np.uint8],
    ) -> Canonical:
        """Canonical forms of nodes (``canonical_interior``'s arguments but the groups).

        Args:
            masks: (n,) uint8 child masks.
            children: node-major ids of the present children in the level below.
            transforms: (as ``children``) uint8, the pointers' mirrors.

        Returns:
            keys (n, 8) uint32, mirrors (n,) uint8 and groups (n,) uint8.
        """
        n = int(masks.shape[0])
        keys = np.zeros((n, 8), dtype=np.uint32)
        mirrors = np.zeros(n, dtype=np.uint8)
        groups = np.zeros(n, dtype=np.uint8)
        if n == 0:
            return Canonical(keys, mirrors, groups)
        first = np.zeros(n, dtype=np.uint32)
        np.cumsum(popcount8(masks[:-1]), out=first[1:])
        inputs = [
            self._upload(np.ascontiguousarray(a, dtype=t) if a.size else np.zeros(1, t))
            for a, t in (
                (masks, np.uint8),
                (first, np.uint32),
                (children, np.uint32),
                (transforms, np.uint8),
            )
        ]
        ctx, queue = self.device.context, self.device.queue
        outputs = [
            cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, a.nbytes) for a in (keys, mirrors, groups)
        ]
        size = -(-n // _LOCAL) * _LOCAL
        self._kernel(queue, (size,), (_LOCAL,), np.int32(n), *inputs[:4], self._groups, *outputs)
        cl.enqueue_copy(queue, keys, outputs[0])
        cl.enqueue_copy(queue, mirrors, outputs[1])
        cl.enqueue_copy(queue, groups, outputs[2])
        queue.finish()
        return Canonical(keys, mirrors, groups)
