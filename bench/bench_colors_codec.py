"""The colour stream's codec (issue 14): bits per voxel, encode speed and PSNR of the builder's
encoder (:class:`svdag_service.builder.color_encode.ColorEncoder`, OpenCL) beside plain RGB8,
a palette and the client's reference encoder (:func:`svdag.colors.encode`).

Colours, each set in the DAG's depth-first voxel order:

- *scenes*: the lossless sampled colours of the colour benchmark's scenes
  (``bench/color_scenes.py``: a textured sphere with a detailed procedural image, a box room
  of several materials, a vertex-coloured scan), built at ``--depths``;
- *synthetic*: the voxels of a sphere shell in a ``2^depth`` grid coloured by a procedural
  3-D texture of their position: ``smooth`` (low-frequency sines), ``textured`` (wood-like
  rings tinted by four octaves of value noise), ``noise`` (uniform random, the worst case).

RGB8 is 24 bits a voxel; the palette ``ceil(log2(unique))`` bits a voxel plus 24 bits an
entry. The encoders' figures are whole streams (header and tables included) at ``E`` =
``--errors``, each checked to decode within ``E``; PSNR is of the decoded colours against
the lossless ones (all channels). Speed: voxels a second of wall time (the OpenCL device's
threads on every core) and a second of this process's CPU time (all its threads: the
figure that does not depend on the other load of the machine), colours given in pieces of
64 Ki voxels as a build gives them. The reference encoder (a Python loop a block) runs on
the first ``--reference-voxels`` voxels of each set only, beside the builder's on the same.

    .venv/bin/python bench/bench_colors_codec.py [--depths 8 9 10] [--errors 0 4 8]
        [--synthetic-depth 8] [--reference-voxels 8192] [--no-scenes]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from svdag import colors
from svdag_service.builder import morton
from svdag_service.builder.color_encode import ColorEncoder

PIECE = 1 << 16


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# --- synthetic colours ----------------------------------------------------------------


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


TEXTURES: dict[str, Callable[[NDArray[np.float64]], NDArray[np.uint8]]] = {
    "smooth": smooth_texture,
    "textured": textured,
    "noise": noise,
}


def synthetic_sets(depth: int) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    ijk = shell_voxels(depth)
    p = (ijk + 0.5) / (1 << depth)
    for name, texture in TEXTURES.items():
        yield f"{name} shell d{depth}", texture(p)


# --- scene colours --------------------------------------------------------------------


def scene_sets(depths: list[int]) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    """The lossless sampled colours of bench/color_scenes.py's scenes at each depth."""
    import color_scenes  # type: ignore[import-not-found]  # (bench/, beside this script)

    from svdag_service.builder.pipeline import BuildOptions, build_mesh

    scenes = [
        ("textured sphere", color_scenes.textured_sphere),
        ("box room", color_scenes.box_room),
        ("vertex-coloured scan", color_scenes.vertex_colored_scan),
    ]
    for title, make in scenes:
        data, name = make()
        for depth in depths:
            options = BuildOptions(depth=depth, colors=True, color_error=0)
            kind = name.rsplit(".", 1)[1]
            built = build_mesh(data, options, file_type=kind, keep_voxel_colors=True)
            assert built.voxel_colors is not None
            yield f"{title} d{depth}", built.voxel_colors


# --- figures ----------------------------------------------------------------------------


def palette_bits(rgb: NDArray[np.uint8]) -> float:
    """Bits a voxel of a palette: an index of ceil(log2(unique)) bits, 24 bits an entry."""
    packed = rgb[:, 0].astype(np.int64) << 16 | rgb[:, 1].astype(np.int64) << 8 | rgb[:, 2]
    unique = int(np.count_nonzero(np.bincount(packed, minlength=1 << 24)))
    return math.ceil(math.log2(max(unique, 2))) + 24 * unique / len(rgb)


def psnr_db(mse: float) -> float:
    """The PSNR in dB of 8-bit channels of mean squared error ``mse`` (inf: none)."""
    return math.inf if mse == 0 else 10 * math.log10(255**2 / mse)


@dataclass(frozen=True)
class Figures:
    bits: float  # bits a voxel, the whole stream
    psnr: float  # dB
    wall_rate: float  # voxels a second
    cpu_rate: float  # voxels a CPU second


def checked(
    rgb: NDArray[np.uint8], data: bytes, error: int, indices: NDArray[np.int64] | None = None
) -> float:
    """The PSNR of the stream ``data`` against the lossless colours ``rgb`` (n, 3), after
    checking every channel within ``error``: of every voxel, or of the voxel ``indices``
    only (sorted). Decoded a piece of :data:`PIECE` voxels at a time (memory stays small at
    any depth)."""
    stream = colors.ColorStream.parse(data)
    assert stream.count == len(rgb), (stream.count, len(rgb))
    where = np.arange(len(rgb), dtype=np.int64) if indices is None else indices
    worst, squares = 0, 0.0
    for lo in range(0, len(where), PIECE):
        piece = where[lo : lo + PIECE]
        diff = stream.colors_at(piece).astype(np.int16) - rgb[piece]
        worst = max(worst, int(np.abs(diff).max(initial=0)))
        squares += float(np.square(diff, dtype=np.float64).sum())
    assert worst <= error, (worst, error)
    return psnr_db(squares / max(3 * len(where), 1))


def builder_encode(rgb: NDArray[np.uint8], error: int) -> tuple[bytes, float, float]:
    """The builder's stream of ``rgb`` (n, 3) at ``error``, given in pieces as a build
    gives them, and the seconds it took: wall, and this process's CPU (all threads)."""
    encoder = ColorEncoder(error)
    wall, cpu = time.perf_counter(), time.process_time()
    for lo in range(0, len(rgb), PIECE):
        encoder.add(rgb[lo : lo + PIECE])
    data = encoder.finish()
    return data, time.perf_counter() - wall, time.process_time() - cpu


def builder_figures(rgb: NDArray[np.uint8], error: int) -> Figures:
    data, wall, cpu = builder_encode(rgb, error)
    quality = checked(rgb, data, error)
    return Figures(8 * len(data) / len(rgb), quality, len(rgb) / wall, len(rgb) / cpu)


def reference_figures(rgb: NDArray[np.uint8], error: int) -> Figures:
    wall, cpu = time.perf_counter(), time.process_time()
    data = colors.encode(rgb, error)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    quality = checked(rgb, data, error)
    return Figures(8 * len(data) / len(rgb), quality, len(rgb) / wall, len(rgb) / cpu)


def _rate(rate: float) -> str:
    """Voxels a second, in millions (or thousands below 10k)."""
    return f"{rate / 1e6:6.2f} M" if rate >= 1e4 else f"{rate / 1e3:6.1f} k"


def report(name: str, rgb: NDArray[np.uint8], errors: list[int], reference: int) -> None:
    print(f"{name}: {len(rgb)} voxels, RGB8 24.00, palette {palette_bits(rgb):.2f} bits/voxel")
    sample = rgb[:reference]
    for error in errors:
        ours = builder_figures(rgb, error)
        line = (
            f"  E={error:<3} {ours.bits:6.2f} bits/voxel  PSNR {ours.psnr:6.2f} dB  "
            f"{_rate(ours.wall_rate)}vox/s {_rate(ours.cpu_rate)}vox/CPU-s"
        )
        if len(sample):
            ref = reference_figures(sample, error)
            mine = builder_figures(sample, error)
            line += (
                f"  | first {len(sample)}: reference {ref.bits:6.2f} "
                f"({_rate(ref.cpu_rate)}vox/CPU-s), builder {mine.bits:6.2f}"
            )
        print(line, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--depths", type=int, nargs="+", default=[8, 9, 10])
    parser.add_argument("--errors", type=int, nargs="+", default=[0, 4, 8])
    parser.add_argument("--synthetic-depth", type=int, default=8)
    parser.add_argument("--reference-voxels", type=int, default=8192)
    parser.add_argument("--no-scenes", action="store_true", help="synthetic shells only")
    args = parser.parse_args()
    warm = ColorEncoder(0)  # the kernel's build stays out of the timings
    warm.add(np.zeros((1, 3), np.uint8))
    warm.finish()
    from svdag_opencl.device import get_context

    device = get_context().description
    print(
        f"CPU: {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; "
        f"OpenCL: {device['device']} ({device['platform']})"
    )
    sets = list(synthetic_sets(args.synthetic_depth))
    for name, rgb in sets:
        report(name, rgb, args.errors, args.reference_voxels)
    if not args.no_scenes:
        for name, rgb in scene_sets(args.depths):
            report(name, rgb, args.errors, args.reference_voxels)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
