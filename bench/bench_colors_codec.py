"""Bits per voxel of the colour stream (:mod:`svdag.colors`) against plain RGB8 and a palette.

Synthetic surfaces: the voxels of a sphere shell in a ``2^depth`` grid, in the DAG's
depth-first voxel order (Morton order of the 4x4x4 leaves, ``x + 4 y + 16 z`` inside a
leaf), coloured by a procedural 3D texture of the voxel's position:

- ``smooth``: a few low-frequency sines per channel (a painted gradient);
- ``textured``: wood-like rings tinted by value noise of four octaves a channel;
- ``noise``: uniform random colours (the worst case).

RGB8 is 24 bits a voxel; the palette is ``ceil(log2(unique))`` bits a voxel plus 24 bits
a palette entry. The block codec's figure is the whole stream (header and tables
included) at ``E`` = 0, 4 and 8, checked to decode within ``E``.

    .venv/bin/python bench/bench_colors_codec.py [--depth 7] [--errors 0 4 8]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from svdag import colors
from svdag_service.builder import morton


def shell_voxels(depth: int) -> NDArray[np.int64]:
    """(n, 3) int64: the voxels within half a voxel of a sphere of radius 0.45 * 2^depth,
    in the DAG's depth-first order."""
    size = 1 << depth
    axis = np.arange(size) + 0.5 - size / 2
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    radius = np.sqrt(x * x + y * y + z * z)
    ijk = np.argwhere(np.abs(radius - 0.45 * size) < 0.75).astype(np.int64)
    leaf = morton.encode(ijk >> 2).astype(np.int64)
    inner = (ijk[:, 0] & 3) | (ijk[:, 1] & 3) << 2 | (ijk[:, 2] & 3) << 4
    return ijk[np.argsort(leaf << 6 | inner, kind="stable")]


def _to_rgb(channels: NDArray[np.float64]) -> NDArray[np.uint8]:
    return np.clip(np.rint(channels), 0, 255).astype(np.uint8)


def smooth_texture(p: NDArray[np.float64]) -> NDArray[np.uint8]:
    """Low-frequency sines of the position ``p`` (n, 3) in [0, 1)."""
    r = 128 + 100 * np.sin(2 * np.pi * (p[:, 0] + 0.5 * p[:, 1]))
    g = 128 + 90 * np.sin(2 * np.pi * (1.5 * p[:, 1] - p[:, 2]) + 1.0)
    b = 120 + 80 * np.cos(2 * np.pi * (p[:, 2] + p[:, 0]))
    return _to_rgb(np.stack([r, g, b], axis=1))


def value_noise(
    p: NDArray[np.float64], cells: int, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Trilinear value noise in [0, 1] of ``p`` (n, 3) in [0, 1), ``cells`` lattice cells."""
    lattice = rng.random((cells + 1, cells + 1, cells + 1))
    q = p * cells
    i = np.minimum(q.astype(np.int64), cells - 1)
    f = q - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for corner in range(8):
        d = np.array([corner & 1, corner >> 1 & 1, corner >> 2 & 1])
        weight = np.prod(np.where(d, f, 1 - f), axis=1)
        out += weight * lattice[i[:, 0] + d[0], i[:, 1] + d[1], i[:, 2] + d[2]]
    return out


def textured(p: NDArray[np.float64]) -> NDArray[np.uint8]:
    """A detailed multi-coloured texture: wood-like rings tinted by four octaves of value
    noise, each channel its own."""
    rng = np.random.default_rng(7)
    octaves = [
        sum(value_noise(p, 4 << o, rng) / (1 << o) for o in range(4)) / 1.875 for _ in range(3)
    ]
    tint = np.stack(octaves, axis=1)
    rings = 0.5 + 0.5 * np.sin(40 * np.hypot(p[:, 0] - 0.3, p[:, 2] - 0.6) + 6 * tint[:, 0])
    wood = np.array([150.0, 95.0, 50.0]) + np.outer(rings, [70.0, 50.0, 30.0])
    return _to_rgb(wood * (0.5 + tint))


def noise(p: NDArray[np.float64]) -> NDArray[np.uint8]:
    return np.random.default_rng(3).integers(0, 256, (len(p), 3), dtype=np.uint8)


def palette_bits(rgb: NDArray[np.uint8]) -> float:
    """Bits a voxel of a palette: an index of ceil(log2(unique)) bits, 24 bits an entry."""
    unique = len(np.unique(rgb, axis=0))
    return math.ceil(math.log2(max(unique, 2))) + 24 * unique / len(rgb)


def codec_bits(rgb: NDArray[np.uint8], error: int) -> tuple[float, float, int]:
    """Bits a voxel, encoding seconds and measured error of the block codec at ``error``."""
    start = time.perf_counter()
    data = colors.encode(rgb, error)
    seconds = time.perf_counter() - start
    stats = colors.measure(rgb, data)
    assert stats.max_error <= error, (stats.max_error, error)
    return stats.bits_per_voxel, seconds, stats.max_error


TEXTURES: dict[str, Callable[[NDArray[np.float64]], NDArray[np.uint8]]] = {
    "smooth": smooth_texture,
    "textured": textured,
    "noise": noise,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--depth", type=int, default=7, help="grid of 2^depth voxels a side")
    parser.add_argument("--errors", type=int, nargs="+", default=[0, 4, 8])
    args = parser.parse_args()
    ijk = shell_voxels(args.depth)
    p = (ijk + 0.5) / (1 << args.depth)
    print(f"sphere shell, depth {args.depth}: {len(ijk)} voxels; bits per voxel")
    head = " ".join(f"{'E=' + str(e):>7}" for e in args.errors)
    print(f"{'texture':<9} {'RGB8':>6} {'palette':>8} {head}  (encode s)")
    for name, texture in TEXTURES.items():
        rgb = texture(p)
        figures = [codec_bits(rgb, e) for e in args.errors]
        cells = " ".join(f"{bits:7.2f}" for bits, _, _ in figures)
        times = " ".join(f"{s:.1f}" for _, s, _ in figures)
        print(f"{name:<9} {24:6.2f} {palette_bits(rgb):8.2f} {cells}  ({times})")


if __name__ == "__main__":
    main()
