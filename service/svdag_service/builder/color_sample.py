"""The colour pass of a colour build on OpenCL: each set voxel of a brick gets its colour
(``opencl/svdag_opencl/color_sample.cl``, which states the rule and the steps).

:class:`ColorSampler` holds the device's copy of a mesh's materials and textures (one per
build) and runs the pass on a brick that
:class:`~svdag_service.builder.voxelize.BrickVoxelizer` has just voxelized: the brick's
set leaves (sorted Morton codes, masks) and its triangles are on the device already. The
colours come back in the brick's depth-first voxel order: leaves by increasing code, a
leaf's voxels by increasing bit ``x + 4 y + 16 z``.

May import: numpy, pyopencl, :mod:`svdag_opencl`, :mod:`svdag.format` (popcounts),
:mod:`svdag_service.builder.materials`, :mod:`svdag_service.builder.mesh_errors`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import COLOR_HAS_RGB, COLOR_HAS_UV, SRGB_START_BINS, TEX_INFO_INTS
from svdag_opencl.device import Device

from svdag.format import popcount64
from svdag_service.builder.materials import (
    MeshColors,
    linear_to_srgb8,
    srgb8_to_linear,
    srgb_start,
    srgb_steps,
)
from svdag_service.builder.mesh_errors import MeshTooLarge

__all__ = ["MAX_BRICK_VOXELS", "BrickLeaves", "BrickTriangles", "ColorSampler"]

MAX_BRICK_VOXELS = (1 << 31) - 1
"""Set voxels a brick may have in a colour build (their keys take 8 bytes each)."""
_NO_KEY = np.uint64(0xFFFF_FFFF_FFFF_FFFF)
_GROUP = 64


@dataclass(frozen=True)
class BrickTriangles:
    """A brick's triangles on the device, as the voxelizer set them up.

    Attributes:
        vertices: (n, 9) float64 grid coordinates.
        doubles: the setup kernel's per-triangle constants.
        ints: the per-triangle ints (bounding box, axis, degenerate flag).
        first: (n + 1,) uint32, each triangle's first work-item.
        count: n.
        items: the work-items of the voxelize kernel (``first[n]``).
        segment: tiles per work-item.
        corner: the brick's minimum voxel.
    """

    vertices: Any
    doubles: Any
    ints: Any
    first: Any
    count: int
    items: int
    segment: int
    corner: tuple[int, int, int]


@dataclass(frozen=True)
class BrickLeaves:
    """A brick's set leaves on the device: the leaf grid (set leaf ``i`` holds ``i + 1``),
    and the ``count`` leaves' codes (uint32) and masks (uint64)."""

    grid: Any
    codes: Any
    masks: Any
    count: int


class ColorSampler:
    """The materials and textures of a mesh on the device, and the colour pass.

    Args:
        device: the device (and queue) the bricks are voxelized on.
        colors: the mesh's colour data.

    Attributes:
        fallback_voxels: set voxels that no triangle visited in the walk, coloured by the
            fallback search (none expected).
        constant_bricks: bricks whose triangles all have one material that colours every
            point alike (no texture, no vertex colours): their voxels get its colour
            without the kernels (the rule's result all the same).
        seconds: time spent in the colour pass.
    """

    def __init__(self, device: Device, colors: MeshColors) -> None:
        self.device = device
        self.colors = colors
        self.fallback_voxels = 0
        self.constant_bricks = 0
        self.seconds = 0.0
        self.flags = (COLOR_HAS_UV if colors.uv is not None else 0) | (
            COLOR_HAS_RGB if colors.rgb is not None else 0
        )
        factors = np.array([m.factor for m in colors.materials], dtype=np.float64)
        textures = np.array([m.texture for m in colors.materials], dtype=np.int32)
        info, texels = _texture_tables(colors)
        self._tables = [
            self._upload(factors.reshape(-1)),
            self._upload(textures),
            self._upload(info),
            self._upload(texels),
            self._upload(srgb8_to_linear(np.arange(256))),
            self._upload(srgb_steps()),
            self._upload(srgb_start(SRGB_START_BINS)),
        ]
        self._nearest = device.kernel("color_sample", "nearest_triangles")
        self._shade = device.kernel("color_sample", "shade_leaves")
        self._fallback = device.kernel("color_sample", "nearest_fallback")
        self._shade_listed = device.kernel("color_sample", "shade_listed")
        self._clear = device.kernel("color_sample", "clear_leaves")
        self._missing_capacity = 1 << 10

    def _upload(self, array: NDArray[Any]) -> Any:
        """A read-only device copy of ``array`` (one element of zeros if it is empty)."""
        host = np.ascontiguousarray(array) if array.size else np.zeros(1, array.dtype)
        mf = cl.mem_flags
        return cl.Buffer(self.device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)

    def brick_colors(
        self,
        tris: BrickTriangles,
        mesh_index: NDArray[np.int64],
        leaves: BrickLeaves,
        masks: NDArray[np.uint64],
    ) -> NDArray[np.uint8]:
        """The colours of a voxelized brick's set voxels, and the leaf grid cleared.

        Args:
            tris: the brick's triangles on the device.
            mesh_index: (n,) each of them's index in the mesh (into :attr:`colors`).
            leaves: the brick's set leaves on the device.
            masks: (m,) the same leaves' masks on the host.

        Returns:
            (v, 3) uint8 sRGB, one row per set voxel, in the brick's depth-first order.

        Raises:
            MeshTooLarge: the brick has more than :data:`MAX_BRICK_VOXELS` set voxels.
        """
        start = time.perf_counter()
        try:
            return self._brick_colors(tris, mesh_index, leaves, masks)
        finally:
            self._clear_grid(leaves)
            self.seconds += time.perf_counter() - start

    def _brick_colors(
        self,
        tris: BrickTriangles,
        mesh_index: NDArray[np.int64],
        leaves: BrickLeaves,
        masks: NDArray[np.uint64],
    ) -> NDArray[np.uint8]:
        counts = popcount64(masks).astype(np.int64)
        total = int(counts.sum())
        if total > MAX_BRICK_VOXELS:
            raise MeshTooLarge(
                f"a brick has {total} set voxels; a colour build takes at most "
                f"{MAX_BRICK_VOXELS} a brick (use a smaller brick depth)"
            )
        if total == 0:
            return np.zeros((0, 3), dtype=np.uint8)
        constant = self._constant_colour(mesh_index)
        if constant is not None:
            self.constant_bricks += 1
            return np.tile(constant, (total, 1))
        base = np.zeros(len(masks), dtype=np.uint32)
        base[1:] = np.cumsum(counts[:-1])
        ctx, queue, mf = self.device.context, self.device.queue, cl.mem_flags
        base_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=base)
        keys = cl.Buffer(ctx, mf.READ_WRITE, 8 * total)
        cl.enqueue_fill_buffer(queue, keys, np.array([_NO_KEY]), 0, 8 * total)
        self._nearest(
            queue, (_round_up(tris.items),), (_GROUP,), tris.doubles, tris.ints, tris.first,
            np.uint32(tris.count), np.int32(tris.segment), _int4(tris.corner), tris.vertices,
            leaves.grid, leaves.masks, base_buf, keys,
        )  # fmt: skip
        attributes = self._attributes(mesh_index)
        rgb = cl.Buffer(ctx, mf.READ_WRITE, 3 * total)
        listed = self._shade_leaves(tris, leaves, base_buf, keys, attributes, rgb)
        if listed is not None:
            self._fix_listed(tris, keys, attributes, rgb, listed)
        out = np.empty((total, 3), dtype=np.uint8)
        cl.enqueue_copy(queue, out, rgb)
        return out

    def _constant_colour(self, mesh_index: NDArray[np.int64]) -> NDArray[np.uint8] | None:
        """The one colour every voxel of a brick gets when all its triangles have the same
        material, which a point's position cannot change (no vertex colours, no texture
        sampled): that material's factor, encoded as the kernel encodes it. None otherwise."""
        if self.colors.rgb is not None or mesh_index.size == 0:
            return None
        used = self.colors.material[mesh_index]
        first = int(used[0])
        if not np.all(used == first):
            return None
        material = self.colors.materials[first]
        if material.texture >= 0 and self.colors.uv is not None:
            return None
        return linear_to_srgb8(np.asarray(material.factor, dtype=np.float64))

    def _attributes(self, mesh_index: NDArray[np.int64]) -> list[Any]:
        """The brick's triangles' material, UV and vertex colour buffers."""
        colors = self.colors
        out = [self._upload(colors.material[mesh_index])]
        for array, width in ((colors.uv, 6), (colors.rgb, 9)):
            if array is None:
                out.append(self._upload(np.zeros(1, np.float32)))
            else:
                out.append(self._upload(array[mesh_index].reshape(-1, width)))
        return out

    def _scene_args(self, tris: BrickTriangles, attributes: list[Any]) -> list[Any]:
        return [tris.vertices, *attributes, *self._tables, np.uint32(self.flags)]

    def _shade_leaves(
        self,
        tris: BrickTriangles,
        leaves: BrickLeaves,
        base: Any,
        keys: Any,
        attributes: list[Any],
        rgb: Any,
    ) -> tuple[Any, int] | None:
        """Run the shading kernel; the voxels it listed (a buffer and their count), if any."""
        ctx, queue, mf = self.device.context, self.device.queue, cl.mem_flags
        while True:
            listed = cl.Buffer(ctx, mf.READ_WRITE, 16 * self._missing_capacity)
            zero = np.zeros(1, np.uint32)
            count_buf = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=zero)
            self._shade(
                queue, (_round_up(leaves.count),), (_GROUP,), leaves.codes, leaves.masks, base,
                keys, np.uint32(leaves.count), _int4(tris.corner),
                *self._scene_args(tris, attributes), rgb, listed, count_buf,
                np.uint32(self._missing_capacity),
            )  # fmt: skip
            count = np.zeros(1, dtype=np.uint32)
            cl.enqueue_copy(queue, count, count_buf)
            n = int(count[0])
            if n == 0:
                return None
            if n <= self._missing_capacity:
                return listed, n
            self._missing_capacity = max(n, 2 * self._missing_capacity)

    def _fix_listed(
        self,
        tris: BrickTriangles,
        keys: Any,
        attributes: list[Any],
        rgb: Any,
        listed: tuple[Any, int],
    ) -> None:
        """The fallback: the nearest triangle of each listed voxel among all the brick's
        triangles whose bounding box meets it, then its colour."""
        queue = self.device.queue
        buffer, n = listed
        self.fallback_voxels += n
        launch = ((_round_up(n),), (_GROUP,))
        self._fallback(
            queue, *launch, buffer, np.uint32(n), tris.vertices, np.uint32(tris.count), keys
        )
        self._shade_listed(
            queue, *launch, buffer, np.uint32(n), keys, *self._scene_args(tris, attributes), rgb
        )

    def listed_colors(
        self, tris: BrickTriangles, mesh_index: NDArray[np.int64], voxels: NDArray[np.int64]
    ) -> NDArray[np.uint8]:
        """The colours of the given voxels ((k, 3) grid indices in the brick) by the
        fallback search alone: the nearest of the brick's triangles whose bounding box
        meets each voxel's box (what a set voxel the walk did not visit gets).

        Returns:
            (k, 3) uint8 sRGB ((0, 0, 0) where no triangle's box meets the voxel's).
        """
        k = int(voxels.shape[0])
        if k == 0:
            return np.zeros((0, 3), dtype=np.uint8)
        ctx, queue, mf = self.device.context, self.device.queue, cl.mem_flags
        listed = np.zeros((k, 4), dtype=np.int32)
        listed[:, :3] = voxels
        listed[:, 3] = np.arange(k)
        buffer = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=listed)
        keys = cl.Buffer(ctx, mf.READ_WRITE, 8 * k)
        cl.enqueue_fill_buffer(queue, keys, np.array([_NO_KEY]), 0, 8 * k)
        rgb = cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=np.zeros(3 * k, np.uint8))
        self._fix_listed(tris, keys, self._attributes(mesh_index), rgb, (buffer, k))
        out = np.empty((k, 3), dtype=np.uint8)
        cl.enqueue_copy(queue, out, rgb)
        return out

    def _clear_grid(self, leaves: BrickLeaves) -> None:
        if leaves.count:
            self._clear(
                self.device.queue, (_round_up(leaves.count),), (_GROUP,), leaves.grid,
                leaves.codes, np.uint32(leaves.count),
            )  # fmt: skip


def _texture_tables(colors: MeshColors) -> tuple[NDArray[np.int32], NDArray[np.uint32]]:
    """The texture records (TEX_INFO_INTS ints each: first texel, width, height, wrap u,
    wrap v) and all the texels, RGBA8 words (r in the low byte), texture after texture."""
    info = np.zeros((len(colors.textures), TEX_INFO_INTS), dtype=np.int32)
    pieces: list[NDArray[np.uint32]] = []
    at = 0
    for i, texture in enumerate(colors.textures):
        h, w = texture.pixels.shape[:2]
        info[i] = (at, w, h, texture.wrap[0], texture.wrap[1])
        words = np.ascontiguousarray(texture.pixels).reshape(-1, 4).view("<u4").reshape(-1)
        pieces.append(words.astype(np.uint32))
        at += h * w
    texels = np.concatenate(pieces) if pieces else np.zeros(1, np.uint32)
    return info.reshape(-1), texels


def _int4(corner: tuple[int, int, int]) -> NDArray[np.int32]:
    return np.array([*corner, 0], dtype=np.int32)


def _round_up(n: int) -> int:
    return max((n + _GROUP - 1) // _GROUP * _GROUP, _GROUP)
