"""The device node table against the plain-numpy one."""

from __future__ import annotations

import numpy as np
import pytest
from svdag_opencl.device import Device

from svdag import format as svdag_format
from svdag_service.builder import nodetable
from svdag_service.builder.nodetable import DeviceNodeTable
from svdag_service.builder.reduce import DagReducer, NodeTable, leaves_from_voxels, reduce_leaves


@pytest.mark.parametrize("reserved", [True, False])
@pytest.mark.parametrize("width", [2, 8])
def test_same_partition_as_numpy(
    device: Device, width: int, reserved: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Both ways of growing: rows in reserved address space, and rows copied to grow.
    monkeypatch.setattr(nodetable, "_overcommits", lambda: reserved)
    rng = np.random.default_rng(width)
    dev, ref = DeviceNodeTable(device, width, capacity=16), NodeTable(width, capacity=16)
    for size in (1, 7, 500, 3000, 20_000):
        keys = rng.integers(0, 4, (size, width)).astype(np.uint32)
        if size > 100:  # many repeats, inside the batch and of earlier batches
            keys[: size // 3] = keys[size // 3 : 2 * (size // 3)]
        a, b = dev.insert(keys), ref.insert(keys)
        # The same keys get the same ids, different keys different ones, in both tables.
        pairs = {(int(x), int(y)) for x, y in zip(a, b, strict=True)}
        assert len({x for x, _ in pairs}) == len({y for _, y in pairs}) == len(pairs)
        assert np.array_equal(dev.rows[a], keys)
    assert dev.count == ref.count
    assert len(np.unique(dev.rows, axis=0)) == dev.count
    assert dev._reserved == reserved


def test_reduction_gives_the_same_bytes(device: Device) -> None:
    rng = np.random.default_rng(3)
    voxels = rng.integers(0, 64, (4000, 3))
    voxels = np.concatenate([voxels, (voxels % 8) + 24])
    codes, masks = leaves_from_voxels(voxels)
    reducer = DagReducer(6, table=lambda width: DeviceNodeTable(device, width, capacity=8))
    _, root = reducer.add_leaves(codes, masks, 0)
    on_device = reducer.finalize(int(root[0]))
    in_numpy = reduce_leaves(6, codes, masks)
    encode = lambda d: svdag_format.encode(d, voxels=1, origin=(0, 0, 0), voxel_size=1.0)  # noqa: E731
    assert encode(on_device) == encode(in_numpy)
