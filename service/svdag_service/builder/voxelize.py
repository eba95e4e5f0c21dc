"""Conservative surface voxelization on OpenCL, one brick at a time.

The grid of ``2^depth`` voxels a side is cut into bricks of ``2^brick_depth``
voxels. Triangles are binned to the bricks their closed bounding box and plane
touch; each brick with triangles is voxelized by ``opencl/svdag_opencl/voxelize.cl`` into a
leaf-major bit grid, and only its occupied 4x4x4 leaves come back, as sorted
Morton codes with their 64-bit masks. Bricks come out in Morton order, so the
leaves of the whole grid come out sorted too.

Coordinates: *grid coordinates* are mesh coordinates mapped so that voxel
``(i, j, k)`` is the box ``[i, i+1] x [j, j+1] x [k, k+1]``; they are computed
on the host in double precision, as is every per-triangle constant.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pyopencl as cl
from numpy.typing import NDArray
from svdag_opencl.constants import LEAF_CODE_BITS, LEAF_DEPTH, TRI_DOUBLES, TRI_INTS
from svdag_opencl.device import Device

from svdag_service.builder import morton
from svdag_service.builder.color_sample import BrickLeaves, BrickTriangles, ColorSampler
from svdag_service.builder.materials import MeshColors

# Per-triangle constants: TRI_DOUBLES doubles and TRI_INTS ints (layouts in voxelize.cl).
# Leaf codes inside a brick are 3 x LEAF_CODE_BITS bits.
MAX_BRICK_DEPTH = LEAF_DEPTH + LEAF_CODE_BITS
# A triangle thinner than this (in voxels) has no reliable plane; it is voxelized
# as the segment it nearly is (bounding box and edge axes only).
DEGENERATE_WIDTH = 1e-7


def to_grid(
    triangles: NDArray[np.float64], origin: NDArray[np.float64], voxel_size: float
) -> NDArray[np.float64]:
    """Mesh coordinates (n, 3, 3) to grid coordinates (n, 3, 3), float64."""
    return (np.asarray(triangles, dtype=np.float64) - np.asarray(origin, np.float64)) / voxel_size


def voxel_ranges(
    tri: NDArray[np.float64], size: int, corner: tuple[int, int, int] = (0, 0, 0)
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index range of the voxels each closed bounding box touches, within a cube.

    Args:
        tri: (n, 3, 3) grid coordinates.
        size: voxels a side of the cube.
        corner: the cube's minimum voxel.

    Returns:
        lo, hi: (n, 3) int64, inclusive; ``lo > hi`` on some axis means no voxel.
    """
    c = np.asarray(corner, dtype=np.int64)
    lo = np.clip(np.ceil(tri.min(axis=1)) - 1, c, c + size - 1).astype(np.int64)
    hi = np.clip(np.floor(tri.max(axis=1)), c - 1, c + size - 1).astype(np.int64)
    return lo, hi


def triangle_frames(
    tri: NDArray[np.float64], size: int, corner: tuple[int, int, int] = (0, 0, 0)
) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
    """Each triangle's dominant axis and bounding box within a brick, for the kernels.

    Args:
        tri: (n, 3, 3) float64 grid coordinates.
        size: the brick's side in voxels.
        corner: the brick's minimum voxel.

    Returns:
        ints: (m, TRI_INTS) int32: u_min, v_min, w_min, u_max, v_max, w_max (voxel
            index ranges within the brick), w axis, degenerate flag (``voxelize.cl``).
        kept: (m,) int64, which input triangles touch the brick (the others are dropped).
    """
    lo, hi = voxel_ranges(tri, size, corner)
    kept = np.flatnonzero(np.all(lo <= hi, axis=1))
    tri, lo, hi = tri[kept], lo[kept], hi[kept]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.sqrt(np.einsum("ij,ij->i", normal, normal))
    sides = np.diff(tri[:, [0, 1, 2, 0]], axis=1)
    longest = np.sqrt(np.einsum("ijk,ijk->ij", sides, sides).max(axis=1))
    degenerate = norm <= DEGENERATE_WIDTH * np.maximum(longest, 1e-300)
    w_axis = np.where(degenerate, np.argmax(hi - lo, axis=1), np.argmax(np.abs(normal), axis=1))
    rows = np.arange(kept.shape[0])
    ints = np.empty((kept.shape[0], TRI_INTS), dtype=np.int32)
    for slot, shift in enumerate((1, 2, 0)):  # u, v, w
        axis = (w_axis + shift) % 3
        ints[:, slot] = lo[rows, axis]
        ints[:, slot + 3] = hi[rows, axis]
    ints[:, 6] = w_axis
    ints[:, 7] = degenerate
    return ints, kept


@dataclass(frozen=True)
class Brick:
    """One brick of the grid and the triangles that may touch it.

    Attributes:
        coords: (3,) brick coordinates (the brick's minimum corner is ``coords << brick_depth``).
        code: the brick's Morton code among the bricks.
        triangles: (n,) int64 indices into the grid's triangle array.
    """

    coords: tuple[int, int, int]
    code: int
    triangles: NDArray[np.int64]


def bin_triangles(tri: NDArray[np.float64], depth: int, brick_depth: int) -> list[Brick]:
    """The bricks that triangles touch, in Morton order.

    A triangle goes to every brick that its closed bounding box touches and whose
    box its plane crosses (degenerate triangles: bounding box alone).

    Args:
        tri: (n, 3, 3) grid coordinates.
        depth: the grid is ``2^depth`` voxels a side.
        brick_depth: bricks are ``2^brick_depth`` voxels a side.
    """
    size = 1 << depth
    lo, hi = voxel_ranges(tri, size)
    inside = np.flatnonzero(np.all(lo <= hi, axis=1))
    blo = lo[inside] >> brick_depth
    bhi = hi[inside] >> brick_depth
    counts = np.prod(bhi - blo + 1, axis=1)
    owner = np.repeat(np.arange(inside.shape[0]), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(owner.shape[0]) - first[owner]
    span = (bhi - blo + 1)[owner]
    offset = np.stack(
        [rank % span[:, 0], (rank // span[:, 0]) % span[:, 1], rank // (span[:, 0] * span[:, 1])],
        axis=1,
    )
    bricks = blo[owner] + offset
    tri_index = inside[owner]

    # Drop bricks the triangle's plane misses (box/plane overlap, in double).
    t = tri[tri_index]
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    side = float(1 << brick_depth)
    corner = bricks * side
    centre_dist = np.einsum("ij,ij->i", normal, corner + side / 2 - t[:, 0])
    radius = np.abs(normal).sum(axis=1) * side / 2
    keep = np.abs(centre_dist) <= radius * (1 + 1e-9) + 1e-9 * np.linalg.norm(normal, axis=1) * side
    bricks, tri_index = bricks[keep], tri_index[keep]

    codes = morton.encode(bricks) if bricks.size else np.zeros(0, np.uint64)
    order = np.argsort(codes, kind="stable")
    codes, bricks, tri_index = codes[order], bricks[order], tri_index[order]
    if codes.size == 0:
        return []
    starts = np.flatnonzero(np.concatenate([[True], codes[1:] != codes[:-1]]))
    ends = np.append(starts[1:], codes.shape[0])
    return [
        Brick(
            coords=(int(bricks[s, 0]), int(bricks[s, 1]), int(bricks[s, 2])),
            code=int(codes[s]),
            triangles=tri_index[s:e],
        )
        for s, e in zip(starts, ends, strict=True)
    ]


class BrickVoxelizer:
    """Voxelizes bricks of ``2^brick_depth`` voxels with the OpenCL kernels.

    Holds the device buffers (the brick's leaf grid, cleared after each brick).

    Args:
        device: the OpenCL device.
        brick_depth: 2..12.
        segment: the most tiles (4x4 columns) of a tile row one work-item handles.
    """

    def __init__(self, device: Device, brick_depth: int, segment: int = 16) -> None:
        if not LEAF_DEPTH <= brick_depth <= MAX_BRICK_DEPTH:
            raise ValueError(f"brick depth {brick_depth} outside {LEAF_DEPTH}..{MAX_BRICK_DEPTH}")
        self.device = device
        self.brick_depth = brick_depth
        self.size = 1 << brick_depth
        self.segment = segment
        ctx = device.context
        self._setup = device.kernel("voxelize", "setup_triangles")
        self._voxelize = device.kernel("voxelize", "voxelize_tiles")
        self._counts = device.kernel("voxelize", "block_counts")
        self._collect = device.kernel("voxelize", "collect_blocks")
        n_leaves = 1 << (3 * (brick_depth - LEAF_DEPTH))
        n_blocks = max(n_leaves // 64, 1)
        zero = np.zeros(1, np.uint64)
        self.leaves = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * n_leaves)
        self.occupancy = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * n_blocks)
        cl.enqueue_fill_buffer(device.queue, self.leaves, zero, 0, 8 * n_leaves)
        cl.enqueue_fill_buffer(device.queue, self.occupancy, zero, 0, 8 * n_blocks)
        self.count = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4)
        self._capacity = min(n_blocks, 1 << 14)
        self._touched = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * self._capacity)
        self._out_capacity = 0
        self._grow_output(1 << 16)

    def _grow_output(self, leaves: int) -> None:
        if leaves <= self._out_capacity:
            return
        ctx = self.device.context
        self._out_capacity = max(leaves, 2 * self._out_capacity)
        self._codes = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * self._out_capacity)
        self._masks = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * self._out_capacity)

    def voxelize(
        self, tri: NDArray[np.float64], corner: tuple[int, int, int] = (0, 0, 0)
    ) -> tuple[NDArray[np.uint64], NDArray[np.uint64]]:
        """Voxelize triangles into the brick whose minimum voxel is ``corner``.

        Args:
            tri: (n, 3, 3) float64 grid coordinates.
            corner: the brick's minimum voxel (multiples of the brick's size).

        Returns:
            codes: (m,) uint64, sorted Morton codes of the occupied leaves inside the brick.
            masks: (m,) uint64, their masks (non-zero).
        """
        prepared = self.prepare(tri, corner)
        if prepared is None:
            return np.zeros(0, np.uint64), np.zeros(0, np.uint64)
        tris, _ = prepared
        codes, masks = self._collect_leaves(self._fill(tris))
        return codes.astype(np.uint64), masks

    def voxelize_colored(
        self,
        tri: NDArray[np.float64],
        corner: tuple[int, int, int],
        sampler: ColorSampler,
        mesh_index: NDArray[np.int64],
    ) -> tuple[NDArray[np.uint64], NDArray[np.uint64], NDArray[np.uint8]]:
        """:meth:`voxelize`, and the colour of every set voxel.

        Args:
            tri, corner: as for :meth:`voxelize`.
            sampler: the mesh's materials and textures on the device.
            mesh_index: (n,) int64, each triangle's index in the mesh.

        Returns:
            codes, masks: as :meth:`voxelize`'s.
            rgb: (v, 3) uint8 sRGB, one row per set voxel: leaf by leaf as ``codes``,
                within a leaf by increasing bit ``x + 4 y + 16 z``.
        """
        prepared = self.prepare(tri, corner)
        if prepared is None:
            return np.zeros(0, np.uint64), np.zeros(0, np.uint64), np.zeros((0, 3), np.uint8)
        tris, kept = prepared
        codes, masks = self._collect_leaves(self._fill(tris), indexed=True)
        leaves = BrickLeaves(self.leaves, self._codes, self._masks, int(codes.shape[0]))
        rgb = sampler.brick_colors(tris, mesh_index[kept], leaves, masks)
        return codes.astype(np.uint64), masks, rgb

    def prepare(
        self, tri: NDArray[np.float64], corner: tuple[int, int, int]
    ) -> tuple[BrickTriangles, NDArray[np.int64]] | None:
        """The triangles of ``tri`` that may touch the brick at ``corner``, set up on the
        device, and which of ``tri`` they are (int64 indices); None if none does."""
        ints, kept = triangle_frames(tri, self.size, corner)
        if kept.shape[0] == 0:
            return None
        first = self._work_items(ints)
        return self._triangle_buffers(tri[kept], ints, first, corner), kept

    def _work_items(self, ints: NDArray[np.int32]) -> NDArray[np.int64]:
        """(n + 1,) the first work-item of each triangle (and their total, last): one per
        row of leaf tiles of its (u, v) footprint and segment of ``self.segment`` tiles."""
        # Tiles: the (u, v) footprints of leaves, LEAF_DEPTH bits of a voxel coordinate.
        tiles_u = (ints[:, 3] >> LEAF_DEPTH).astype(np.int64) - (ints[:, 0] >> LEAF_DEPTH) + 1
        tiles_v = (ints[:, 4] >> LEAF_DEPTH).astype(np.int64) - (ints[:, 1] >> LEAF_DEPTH) + 1
        first = np.zeros(ints.shape[0] + 1, dtype=np.int64)
        np.cumsum(tiles_v * ((tiles_u + self.segment - 1) // self.segment), out=first[1:])
        if int(first[-1]) >= 1 << 32:
            raise ValueError("too much work for one brick; use a smaller brick depth")
        return first

    def _triangle_buffers(
        self,
        tri: NDArray[np.float64],
        ints: NDArray[np.int32],
        first: NDArray[np.int64],
        corner: tuple[int, int, int],
    ) -> BrickTriangles:
        """The device's per-triangle data of the ``n`` triangles ``tri`` ((n, 3, 3)), set
        up by the ``setup`` kernel."""
        ctx, mf = self.device.context, cl.mem_flags
        n_tri = tri.shape[0]
        vert = np.ascontiguousarray(tri.reshape(n_tri, 9))
        v_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=vert)
        i_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=ints)
        f_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=first.astype(np.uint32))
        d_buf = cl.Buffer(ctx, mf.READ_WRITE, 8 * TRI_DOUBLES * n_tri)
        queue = self.device.queue
        self._setup(queue, (_round_up(n_tri, 64),), (64,), v_buf, i_buf, d_buf, np.uint32(n_tri))
        return BrickTriangles(
            vertices=v_buf,
            doubles=d_buf,
            ints=i_buf,
            first=f_buf,
            count=n_tri,
            items=int(first[-1]),
            segment=self.segment,
            corner=corner,
        )

    def _fill(self, tris: BrickTriangles) -> int:
        """Run the voxelize kernel into the brick's leaves; returns how many blocks it
        touched (listed in ``self._touched``)."""
        queue, ctx, mf = self.device.queue, self.device.context, cl.mem_flags
        while True:
            cl.enqueue_fill_buffer(queue, self.count, np.zeros(1, np.uint32), 0, 4)
            self._voxelize(
                queue,
                (_round_up(tris.items, 64),),
                (64,),
                tris.doubles,
                tris.ints,
                tris.first,
                np.uint32(tris.count),
                np.int32(self.segment),
                np.array([*tris.corner, 0], dtype=np.int32),
                self.leaves,
                self.occupancy,
                self._touched,
                self.count,
                np.uint32(self._capacity),
            )
            count = np.zeros(1, dtype=np.uint32)
            cl.enqueue_copy(queue, count, self.count)
            n = int(count[0])
            if n <= self._capacity:
                return n
            # The list overflowed: the bits are all in the grid, but not every
            # touched block is listed. Clear the grid, grow the list, run again.
            zero = np.zeros(1, np.uint64)
            cl.enqueue_fill_buffer(queue, self.leaves, zero, 0, self.leaves.size)
            cl.enqueue_fill_buffer(queue, self.occupancy, zero, 0, self.occupancy.size)
            self._capacity = max(n, 2 * self._capacity)
            self._touched = cl.Buffer(ctx, mf.READ_WRITE, 4 * self._capacity)

    def _collect_leaves(
        self, n_blocks: int, *, indexed: bool = False
    ) -> tuple[NDArray[np.uint32], NDArray[np.uint64]]:
        """The occupied leaves of the ``n_blocks`` touched blocks, in Morton order (also
        left in ``self._codes`` and ``self._masks``); clears them, or with ``indexed``
        leaves set leaf ``i``'s word at ``i + 1`` for the colour pass (which clears it)."""
        if n_blocks == 0:
            return np.zeros(0, np.uint32), np.zeros(0, np.uint64)
        queue, ctx, mf = self.device.queue, self.device.context, cl.mem_flags
        blocks = np.empty(n_blocks, dtype=np.uint32)
        cl.enqueue_copy(queue, blocks, self._touched)
        blocks.sort()
        b_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=blocks)
        c_buf = cl.Buffer(ctx, mf.READ_WRITE, 4 * n_blocks)
        launch = ((_round_up(n_blocks, 64),), (64,))
        self._counts(queue, *launch, self.occupancy, b_buf, c_buf, np.uint32(n_blocks))
        counts = np.empty(n_blocks, dtype=np.uint32)
        cl.enqueue_copy(queue, counts, c_buf)
        first = np.zeros(n_blocks, dtype=np.int64)
        np.cumsum(counts[:-1], out=first[1:])
        n = int(first[-1] + counts[-1])
        self._grow_output(n)
        f_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=first.astype(np.uint32))
        collect = self._collect
        if indexed:
            collect = self.device.kernel("color_sample", "collect_blocks_indexed")
        collect(
            queue, *launch, self.leaves, self.occupancy, b_buf, f_buf, self._codes, self._masks,
            np.uint32(n_blocks),
        )  # fmt: skip
        codes = np.empty(n, dtype=np.uint32)
        masks = np.empty(n, dtype=np.uint64)
        cl.enqueue_copy(queue, codes, self._codes)
        cl.enqueue_copy(queue, masks, self._masks)
        return codes, masks


def _round_up(n: int, multiple: int) -> int:
    return max((n + multiple - 1) // multiple * multiple, multiple)


def warm_up(device: Device, colors: bool = False) -> None:
    """Build the program and run each kernel once on a tiny input (with ``colors``, the
    colour pass's too).

    PoCL specializes a kernel for its work-group size at the first launch; doing
    that here keeps it out of a build's timings (it is OpenCL set-up, cached on
    disk by PoCL for the next process).
    """
    tri = np.array([[[0.5, 0.5, 0.5], [3.0, 0.5, 0.5], [0.5, 3.0, 1.0]]])
    vox = BrickVoxelizer(device, 2)
    vox.voxelize(tri)
    if colors:
        from svdag_service.builder.materials import Material

        sample = MeshColors(np.zeros(1, np.int32), [Material()])
        vox.voxelize_colored(tri, (0, 0, 0), ColorSampler(device, sample), np.zeros(1, np.int64))


Progress = Callable[[float], None]


def _brick_walk(
    tri: NDArray[np.float64], depth: int, brick_depth: int
) -> Iterator[tuple[float, Brick, tuple[int, int, int]]]:
    """The bricks triangles touch, in Morton order: the fraction of them done once this
    one is, the brick, its minimum voxel."""
    bricks = bin_triangles(tri, depth, brick_depth)
    for done, brick in enumerate(bricks, start=1):
        x, y, z = (c << brick_depth for c in brick.coords)
        yield done / len(bricks), brick, (x, y, z)


def voxelize_grid(
    device: Device,
    tri: NDArray[np.float64],
    depth: int,
    brick_depth: int,
    *,
    progress: Progress | None = None,
) -> Iterator[tuple[int, NDArray[np.uint64], NDArray[np.uint64]]]:
    """Voxelize a whole grid, brick by brick, in Morton order.

    Args:
        device: the OpenCL device.
        tri: (n, 3, 3) float64 grid coordinates.
        depth: the grid is ``2^depth`` voxels a side, ``depth >= 2``.
        brick_depth: bricks are ``2^brick_depth`` voxels a side (at most ``depth``).
        progress: called with the fraction of bricks done.

    Yields:
        ``(brick_code, leaf_codes, masks)`` per brick with set voxels: the brick's
        Morton code among bricks, and its leaves' global Morton codes (sorted) and masks.
    """
    brick_depth = min(brick_depth, depth)
    vox = BrickVoxelizer(device, brick_depth)
    shift = np.uint64(3 * (brick_depth - LEAF_DEPTH))
    for fraction, brick, corner in _brick_walk(tri, depth, brick_depth):
        codes, masks = vox.voxelize(tri[brick.triangles], corner)
        if progress is not None:
            progress(fraction)
        if codes.shape[0]:
            yield brick.code, (np.uint64(brick.code) << shift) | codes, masks


def voxelize_grid_colored(
    device: Device,
    tri: NDArray[np.float64],
    colors: MeshColors,
    depth: int,
    brick_depth: int,
    *,
    progress: Progress | None = None,
    sampler: list[ColorSampler] | None = None,
) -> Iterator[tuple[int, NDArray[np.uint64], NDArray[np.uint64], NDArray[np.uint8]]]:
    """:func:`voxelize_grid` with the colour of every set voxel.

    Bricks come in Morton order and each brick's colours in its depth-first order, so the
    colours of the bricks end to end are the whole grid's depth-first order
    (:mod:`svdag.voxel_order`): a brick is the subtree of its Morton code.

    Args:
        colors: the colour data of ``tri``'s triangles.
        sampler: if given, the :class:`ColorSampler` used is appended to it (its counts
            and time, for the statistics).

    Yields:
        ``(brick_code, leaf_codes, masks, rgb)``: as :func:`voxelize_grid`'s, and (v, 3)
        uint8 sRGB, the brick's set voxels' colours.
    """
    brick_depth = min(brick_depth, depth)
    vox = BrickVoxelizer(device, brick_depth)
    colour = ColorSampler(device, colors)
    if sampler is not None:
        sampler.append(colour)
    shift = np.uint64(3 * (brick_depth - LEAF_DEPTH))
    for fraction, brick, corner in _brick_walk(tri, depth, brick_depth):
        codes, masks, rgb = vox.voxelize_colored(
            tri[brick.triangles], corner, colour, brick.triangles
        )
        if progress is not None:
            progress(fraction)
        if codes.shape[0]:
            yield brick.code, (np.uint64(brick.code) << shift) | codes, masks, rgb
