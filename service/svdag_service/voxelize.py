"""Conservative surface voxelization on OpenCL, one brick at a time.

The grid of ``2^depth`` voxels a side is cut into bricks of ``2^brick_depth``
voxels. Triangles are binned to the bricks their closed bounding box and plane
touch; each brick with triangles is voxelized by ``opencl/voxelize.cl`` into a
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

from svdag_service import morton
from svdag_service.opencl import Device

TRI_DOUBLES = 40
TRI_INTS = 8
MAX_BRICK_DEPTH = 12  # leaf codes inside a brick are 3 x 10 bits
# A triangle thinner than this (in voxels) has no reliable plane; it is voxelized
# as the segment it nearly is (bounding box and edge axes only).
DEGENERATE_WIDTH = 1e-7


def to_grid(
    triangles: NDArray[np.float64], origin: NDArray[np.float64], voxel_size: float
) -> NDArray[np.float64]:
    """Mesh coordinates (n, 3, 3) to grid coordinates (n, 3, 3), float64."""
    return (np.asarray(triangles, dtype=np.float64) - np.asarray(origin, np.float64)) / voxel_size


def voxel_ranges(
    tri: NDArray[np.float64], size: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index range of the voxels each closed bounding box touches, clipped to ``[0, size)``.

    Args:
        tri: (n, 3, 3) grid coordinates.
        size: voxels a side of the region.

    Returns:
        lo, hi: (n, 3) int64, inclusive; ``lo > hi`` on some axis means no voxel.
    """
    lo = np.ceil(tri.min(axis=1)) - 1
    hi = np.floor(tri.max(axis=1))
    lo = np.clip(lo, 0, size - 1).astype(np.int64)
    hi = np.clip(hi, -1, size - 1).astype(np.int64)
    return lo, hi


def triangle_setup(
    tri: NDArray[np.float64], size: int
) -> tuple[NDArray[np.float64], NDArray[np.int32], NDArray[np.int64]]:
    """The kernel's per-triangle constants for triangles in a brick's coordinates.

    Args:
        tri: (n, 3, 3) float64, grid coordinates relative to the brick's minimum corner.
        size: the brick's side in voxels.

    Returns:
        doubles: (m, TRI_DOUBLES) float64 (layout in ``voxelize.cl``).
        ints: (m, TRI_INTS) int32.
        kept: (m,) int64, which input triangles touch the brick (the others are dropped).
    """
    lo, hi = voxel_ranges(tri, size)
    kept = np.flatnonzero(np.all(lo <= hi, axis=1))
    tri, lo, hi = tri[kept], lo[kept], hi[kept]
    m = tri.shape[0]
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    edges = np.stack([v1 - v0, v2 - v1, v0 - v2], axis=1)  # (m, 3 edges, 3)
    starts = tri  # edge i starts at vertex i
    opposite = tri[:, [2, 0, 1]]
    normal = np.cross(edges[:, 0], -edges[:, 2])
    norm = np.linalg.norm(normal, axis=1)
    longest = np.linalg.norm(edges, axis=2).max(axis=1)
    degenerate = norm <= DEGENERATE_WIDTH * np.maximum(longest, 1e-300)

    extent = hi - lo
    w_axis = np.where(degenerate, np.argmax(extent, axis=1), np.argmax(np.abs(normal), axis=1))
    rows = np.arange(m)
    u_axis = (w_axis + 1) % 3
    v_axis = (w_axis + 2) % 3

    doubles = np.zeros((m, TRI_DOUBLES), dtype=np.float64)
    # Plane: oriented so that its w component is positive.
    with np.errstate(divide="ignore", invalid="ignore"):
        n = normal / np.where(degenerate, 1.0, norm)[:, None]
        n_w = n[rows, w_axis]
        n = n * np.where(n_w < 0, -1.0, 1.0)[:, None]
        n_w = np.abs(n_w)
        n_u, n_v = n[rows, u_axis], n[rows, v_axis]
        d = np.einsum("ij,ij->i", n, v0)
        safe_w = np.where(degenerate, 1.0, n_w)
        doubles[:, 0] = (d - np.maximum(n_u, 0) - np.maximum(n_v, 0)) / safe_w - 1.0
        doubles[:, 1] = (d - np.minimum(n_u, 0) - np.minimum(n_v, 0)) / safe_w
        doubles[:, 2] = -n_u / safe_w
        doubles[:, 3] = -n_v / safe_w
    doubles[degenerate, :4] = 0.0

    # Edge axes of the three projections: (u, v), (v, w), (w, u).
    planes = ((u_axis, v_axis), (v_axis, w_axis), (w_axis, u_axis))
    for p, (a_axis, b_axis) in enumerate(planes):
        for e in range(3):
            edge = edges[:, e]
            alpha = -edge[rows, b_axis]
            beta = edge[rows, a_axis]
            length = np.hypot(alpha, beta)
            scale = np.where(length > 0, 1.0 / np.where(length > 0, length, 1.0), 0.0)
            alpha, beta = alpha * scale, beta * scale
            s = starts[:, e]
            o = opposite[:, e]
            p_edge = alpha * s[rows, a_axis] + beta * s[rows, b_axis]
            p_other = alpha * o[rows, a_axis] + beta * o[rows, b_axis]
            t_min = np.minimum(p_edge, p_other)
            t_max = np.maximum(p_edge, p_other)
            col = 4 + 4 * (3 * p + e)
            doubles[:, col] = alpha
            doubles[:, col + 1] = beta
            doubles[:, col + 2] = t_min - np.maximum(alpha, 0) - np.maximum(beta, 0)
            doubles[:, col + 3] = t_max - np.minimum(alpha, 0) - np.minimum(beta, 0)

    ints = np.zeros((m, TRI_INTS), dtype=np.int32)
    ints[:, 0] = lo[rows, u_axis]
    ints[:, 1] = lo[rows, v_axis]
    ints[:, 2] = lo[rows, w_axis]
    ints[:, 3] = hi[rows, u_axis]
    ints[:, 4] = hi[rows, v_axis]
    ints[:, 5] = hi[rows, w_axis]
    ints[:, 6] = w_axis
    ints[:, 7] = degenerate
    return doubles, ints, kept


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
        chunk: columns per work-group (a power of two).
    """

    def __init__(self, device: Device, brick_depth: int, chunk: int = 32) -> None:
        if not 2 <= brick_depth <= MAX_BRICK_DEPTH:
            raise ValueError(f"brick depth {brick_depth} outside 2..{MAX_BRICK_DEPTH}")
        self.device = device
        self.brick_depth = brick_depth
        self.size = 1 << brick_depth
        self.chunk = chunk
        ctx = device.context
        self._voxelize = device.kernel("voxelize", "voxelize_columns")
        self._collect = device.kernel("voxelize", "collect_leaves")
        n_leaves = 1 << (3 * (brick_depth - 2))
        self.leaves = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * n_leaves)
        cl.enqueue_fill_buffer(device.queue, self.leaves, np.zeros(1, np.uint64), 0, 8 * n_leaves)
        self.count = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4)
        self._capacity = min(n_leaves, 1 << 16)
        self._touched = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * self._capacity)
        self._masks = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * self._capacity)

    def _ensure_capacity(self, capacity: int) -> None:
        if capacity <= self._capacity:
            return
        ctx = self.device.context
        self._capacity = capacity
        self._touched = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 4 * capacity)
        self._masks = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 8 * capacity)

    def voxelize(self, tri: NDArray[np.float64]) -> tuple[NDArray[np.uint64], NDArray[np.uint64]]:
        """Voxelize triangles given in the brick's grid coordinates.

        Args:
            tri: (n, 3, 3) float64, grid coordinates minus the brick's minimum corner.

        Returns:
            codes: (m,) uint64, sorted Morton codes of the occupied leaves inside the brick.
            masks: (m,) uint64, their masks (non-zero).
        """
        doubles, ints, _ = triangle_setup(tri, self.size)
        if doubles.shape[0] == 0:
            return np.zeros(0, np.uint64), np.zeros(0, np.uint64)
        columns = (ints[:, 3] - ints[:, 0] + 1).astype(np.int64) * (ints[:, 4] - ints[:, 1] + 1)
        chunks = (columns + self.chunk - 1) // self.chunk
        chunk_tri = np.repeat(np.arange(doubles.shape[0], dtype=np.uint32), chunks)
        first_chunk = np.concatenate([[0], np.cumsum(chunks)[:-1]])
        chunk_first = (
            (np.arange(chunk_tri.shape[0], dtype=np.int64) - first_chunk[chunk_tri]) * self.chunk
        ).astype(np.uint32)

        queue = self.device.queue
        ctx = self.device.context
        mf = cl.mem_flags
        d_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=doubles)
        i_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=ints)
        ct_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=chunk_tri)
        cf_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=chunk_first)
        while True:
            cl.enqueue_fill_buffer(queue, self.count, np.zeros(1, np.uint32), 0, 4)
            self._voxelize(
                queue,
                (int(chunk_tri.shape[0]) * self.chunk,),
                (self.chunk,),
                d_buf,
                i_buf,
                ct_buf,
                cf_buf,
                self.leaves,
                self._touched,
                self.count,
                np.uint32(self._capacity),
            )
            count = np.zeros(1, dtype=np.uint32)
            cl.enqueue_copy(queue, count, self.count)
            n = int(count[0])
            if n <= self._capacity:
                break
            # The list overflowed: the bits are all in the grid, but not every
            # occupied leaf is listed. Clear the grid, grow the list, run again.
            cl.enqueue_fill_buffer(queue, self.leaves, np.zeros(1, np.uint64), 0, self.leaves.size)
            self._ensure_capacity(max(n, 2 * self._capacity))
        codes = np.empty(n, dtype=np.uint32)
        masks = np.empty(n, dtype=np.uint64)
        if n:
            self._collect(queue, (n,), None, self.leaves, self._touched, self._masks, np.uint32(n))
            cl.enqueue_copy(queue, codes, self._touched)
            cl.enqueue_copy(queue, masks, self._masks)
        order = np.argsort(codes)
        return codes[order].astype(np.uint64), masks[order]


Progress = Callable[[float], None]


def voxelize_grid(
    device: Device,
    tri: NDArray[np.float64],
    depth: int,
    brick_depth: int,
    *,
    chunk: int | None = None,
    progress: Progress | None = None,
) -> Iterator[tuple[int, NDArray[np.uint64], NDArray[np.uint64]]]:
    """Voxelize a whole grid, brick by brick, in Morton order.

    Args:
        device: the OpenCL device.
        tri: (n, 3, 3) float64 grid coordinates.
        depth: the grid is ``2^depth`` voxels a side, ``depth >= 2``.
        brick_depth: bricks are ``2^brick_depth`` voxels a side (at most ``depth``).
        chunk: columns per work-group; by default from the triangles' typical size.
        progress: called with the fraction of bricks done.

    Yields:
        ``(brick_code, leaf_codes, masks)`` per brick with set voxels: the brick's
        Morton code among bricks, and its leaves' global Morton codes (sorted) and masks.
    """
    brick_depth = min(brick_depth, depth)
    bricks = bin_triangles(tri, depth, brick_depth)
    if chunk is None:
        chunk = _chunk_for(tri)
    vox = BrickVoxelizer(device, brick_depth, chunk)
    shift = np.uint64(3 * (brick_depth - 2))
    for done, brick in enumerate(bricks, start=1):
        corner = np.array(brick.coords, dtype=np.float64) * float(1 << brick_depth)
        codes, masks = vox.voxelize(tri[brick.triangles] - corner)
        if progress is not None:
            progress(done / len(bricks))
        if codes.shape[0]:
            yield brick.code, (np.uint64(brick.code) << shift) | codes, masks


def _chunk_for(tri: NDArray[np.float64]) -> int:
    """Columns per work-group: about the median triangle's column count, 4..64."""
    if tri.shape[0] == 0:
        return 8
    ext = tri.max(axis=1) - tri.min(axis=1) + 1.0
    area = np.sort(ext, axis=1)[:, :2].prod(axis=1)
    median = float(np.median(area))
    chunk = 4
    while chunk < 64 and chunk < median:
        chunk *= 2
    return chunk
