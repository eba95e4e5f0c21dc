from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from svdag_opencl.device import Device, get_context

from svdag_service.builder import morton
from svdag_service.builder.voxelize import voxelize_grid


@pytest.fixture(scope="session")
def device() -> Device:
    return get_context()


def voxel_set(
    device: Device, tri: NDArray[np.float64], depth: int, brick_depth: int = 10
) -> set[tuple[int, int, int]]:
    """The voxels the OpenCL kernels set for triangles in grid coordinates."""
    out: set[tuple[int, int, int]] = set()
    for _, codes, masks in voxelize_grid(device, tri, depth, brick_depth):
        leaf = morton.decode(codes) * 4
        for bit in range(64):
            on = (masks >> np.uint64(bit)) & np.uint64(1) == 1
            offset = np.array([bit & 3, (bit >> 2) & 3, bit >> 4])
            out.update(map(tuple, (leaf[on] + offset).tolist()))
    return out
