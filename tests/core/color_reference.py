"""An independent plain-numpy float64 reference of the colour rule (issue 14).

A set voxel's colour is that of the triangle, among those that meet its box, whose
point nearest to the voxel's centre is nearest (distances compared as float32, ties to
the lower triangle index, as the builder documents); at that point: factor x texture
(bilinear, with the sampler's wrap, texels decoded from sRGB) x vertex colour, in linear
RGB, then encoded to 8-bit sRGB by the formula (rounding half up).

Written apart from the kernels: the nearest point is found by solving for the plane's
barycentrics and, outside the triangle, taking the nearest point of the three sides; the
triangle/box test is :func:`tests.core.reference._sat`'s separating axes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .reference import _sat, candidate_cells

REPEAT, CLAMP, MIRROR = 0, 1, 2


def srgb_decode(codes: NDArray[Any]) -> NDArray[np.float64]:
    s = np.asarray(codes, dtype=np.float64) / 255.0
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def srgb_encode(linear: NDArray[np.float64]) -> NDArray[np.uint8]:
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.floor(s * 255.0 + 0.5).astype(np.uint8)


def _segment_weights(
    p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    ab = b - a
    len2 = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", p - a, ab) / np.where(len2 > 0, len2, 1.0)
    t = np.where(len2 > 0, np.clip(t, 0.0, 1.0), 0.0)
    q = a + t[:, None] * ab
    return t, np.einsum("ij,ij->i", q - p, q - p)


def nearest_weights(
    p: NDArray[np.float64], tri: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Barycentric weights (m, 3) of the point of each triangle (m, 3, 3) nearest to
    each point (m, 3), and the squared distances (m,)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2, d = b - a, c - a, p - a
    g11, g12, g22 = (np.einsum("ij,ij->i", x, y) for x, y in ((e1, e1), (e1, e2), (e2, e2)))
    r1, r2 = np.einsum("ij,ij->i", d, e1), np.einsum("ij,ij->i", d, e2)
    det = g11 * g22 - g12 * g12
    ok = det > 1e-30 * np.maximum(g11 * g22, 1e-300)
    safe = np.where(ok, det, 1.0)
    wb = (g22 * r1 - g12 * r2) / safe
    wc = (g11 * r2 - g12 * r1) / safe
    inside = ok & (wb >= 0) & (wc >= 0) & (wb + wc <= 1)
    weights = np.stack([1 - wb - wc, wb, wc], axis=1)
    q = weights[:, 0:1] * a + weights[:, 1:2] * b + weights[:, 2:3] * c
    dist = np.where(inside, np.einsum("ij,ij->i", q - p, q - p), np.inf)
    sides = ((0, 1), (1, 2), (2, 0))
    for i, j in sides:
        t, dd = _segment_weights(p, tri[:, i], tri[:, j])
        better = ~inside & (dd < dist)
        w = np.zeros_like(weights)
        w[:, i] = 1 - t
        w[:, j] = t
        weights = np.where(better[:, None], w, weights)
        dist = np.where(better, dd, dist)
    return weights, dist


def _wrap(i: NDArray[np.int64], n: int, mode: int) -> NDArray[np.int64]:
    if mode == CLAMP:
        return np.clip(i, 0, n - 1)
    if mode == MIRROR:
        m = np.mod(i, 2 * n)
        return np.where(m < n, m, 2 * n - 1 - m)
    return np.mod(i, n)


def bilinear(
    pixels: NDArray[np.uint8], wrap: tuple[int, int], uv: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Linear RGB (m, 3) of an sRGB texture (h, w, 4) at UVs (m, 2) (v up, row 0 at v = 1)."""
    h, w = pixels.shape[:2]
    linear = srgb_decode(pixels[..., :3].astype(np.float64))
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    out = np.zeros((uv.shape[0], 3))
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                           (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):  # fmt: skip
        xi, yi = _wrap(x0 + dx, w, wrap[0]), _wrap(y0 + dy, h, wrap[1])
        out += weight * linear[yi, xi]
    return out


@dataclass
class Scene:
    """Triangles in grid coordinates and what colours them.

    Attributes:
        tri: (n, 3, 3) grid coordinates.
        factor: (n, 3) linear RGB per triangle.
        rgb: (n, 3, 3) linear vertex colours, or None.
        uv: (n, 3, 2), or None.
        texture: (n,) index into ``textures`` (-1: none), or None.
        textures: (pixels (h, w, 4) uint8 sRGB, (wrap u, wrap v)).
    """

    tri: NDArray[np.float64]
    factor: NDArray[np.float64]
    rgb: NDArray[np.float64] | None = None
    uv: NDArray[np.float64] | None = None
    texture: NDArray[np.int64] | None = None
    textures: tuple[tuple[NDArray[np.uint8], tuple[int, int]], ...] = ()


def _pairs(
    tri: NDArray[np.float64], voxels: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(triangle, voxel row) pairs whose boxes may meet: each triangle's bounding box grown
    by one voxel, against the set voxels (looked up in a dense grid: small depths)."""
    size = int(voxels.max()) + 3 if len(voxels) else 1
    rows = np.full((size,) * 3, -1, dtype=np.int64)
    rows[voxels[:, 0], voxels[:, 1], voxels[:, 2]] = np.arange(len(voxels))
    owner, cells = candidate_cells(tri, size)
    row = rows[cells[:, 0], cells[:, 1], cells[:, 2]]
    keep = row >= 0
    return owner[keep], row[keep]


def reference_colors(
    scene: Scene, voxels: NDArray[np.int64], eps: float = 1e-9
) -> NDArray[np.uint8]:
    """(m, 3) uint8 sRGB: the rule's colour of each set voxel (m, 3) of the scene; a voxel
    no triangle meets (within ``eps``) gets (0, 0, 0)."""
    t, row = _pairs(scene.tri, voxels)
    centre = voxels[row] + 0.5
    meets = _sat(scene.tri[t] - centre[:, None, :], 0.5 + eps)
    t, row, centre = t[meets], row[meets], centre[meets]
    weights, dist = nearest_weights(centre.astype(np.float64), scene.tri[t])
    # Nearest per voxel: float32 distance, then the lower triangle index.
    order = np.lexsort((t, dist.astype(np.float32), row))
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = row[order][1:] != row[order][:-1]
    pick = order[first]
    out = np.zeros((voxels.shape[0], 3), dtype=np.uint8)
    out[row[pick]] = srgb_encode(_shade(scene, t[pick], weights[pick]))
    return out


def _shade(scene: Scene, t: NDArray[np.int64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    rgb = scene.factor[t].astype(np.float64).copy()
    if scene.rgb is not None:
        rgb *= np.einsum("ij,ijk->ik", w, scene.rgb[t])
    if scene.uv is not None and scene.texture is not None:
        uv = np.einsum("ij,ijk->ik", w, scene.uv[t])
        for x, (pixels, wrap) in enumerate(scene.textures):
            on = scene.texture[t] == x
            rgb[on] *= bilinear(pixels, wrap, uv[on])
    return rgb


def interior(
    voxels: NDArray[np.int64], colors: NDArray[np.uint8], depth: int, margin: int = 2
) -> NDArray[np.bool_]:
    """(m,) which voxels lie at least ``margin`` voxels (Chebyshev) from a colour edge:
    every set voxel within ``margin`` of them has their colour (a dense grid: small depths)."""
    n = (1 << depth) + 2 * margin
    key = colors.astype(np.int64) @ np.array([1, 256, 65536])
    grid = np.full((n, n, n), -1, dtype=np.int64)
    at = voxels + margin
    grid[at[:, 0], at[:, 1], at[:, 2]] = key
    ok = np.ones(voxels.shape[0], dtype=bool)
    r = range(-margin, margin + 1)
    for dx in r:
        for dy in r:
            for dz in r:
                near = grid[at[:, 0] + dx, at[:, 1] + dy, at[:, 2] + dz]
                ok &= (near == -1) | (near == key)
    return ok
