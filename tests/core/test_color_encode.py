"""The builder's colour encoder (builder.color_encode, opencl color_encode.cl) against the
client's decoder (svdag.colors, the reference): every channel of every voxel within the
error (exact when lossless), the same bytes whatever the pieces, and sizes no worse than
svdag.colors.encode's."""

from __future__ import annotations

import re

import numpy as np
import pytest
from numpy.typing import NDArray
from svdag_opencl.device import Device, kernel_source

from svdag import colors
from svdag_service.builder.color_encode import CHUNK, ColorEncoder

ERRORS = [0, 1, 4, 8]


def smooth(n: int, seed: int = 0) -> NDArray[np.uint8]:
    """(n, 3) slow sines along the sequence, a gradient."""
    t = np.arange(n)[:, None] / 500.0
    phase = np.random.default_rng(seed).random(3) * 6
    return to_rgb(128 + 100 * np.sin(t * [1.0, 1.7, 0.6] + phase))


def to_rgb(channels: NDArray[np.float64]) -> NDArray[np.uint8]:
    out: NDArray[np.uint8] = np.clip(np.rint(channels), 0, 255).astype(np.uint8)
    return out


def noisy(n: int, seed: int = 1) -> NDArray[np.uint8]:
    """(n, 3) uniform random colours."""
    return np.random.default_rng(seed).integers(0, 256, (n, 3), dtype=np.uint8)


def textured(n: int, seed: int = 2) -> NDArray[np.uint8]:
    """(n, 3) a texture seen along a surface: a random walk over a procedural image
    (stripes and value noise), with jumps where the walk moves to another place."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 0.7, (n, 2))
    jumps = rng.random(n) < 1 / 64
    steps[jumps] = rng.uniform(-200, 200, (int(jumps.sum()), 2))
    uv = np.cumsum(steps, axis=0)
    lattice = rng.random((64, 64, 3))
    cell = np.floor(uv / 8).astype(np.int64) % 64
    noise = lattice[cell[:, 0], cell[:, 1]]
    stripes = 0.5 + 0.5 * np.sin(uv[:, :1] / 5 + 3 * noise[:, :1])
    base = np.array([160.0, 100.0, 60.0]) + stripes * [70.0, 50.0, 30.0]
    return to_rgb(base * (0.6 + 0.5 * noise))


def encode(rgb: NDArray[np.uint8], error: int, device: Device, pieces: int = 1) -> bytes:
    """The stream of ``rgb`` given to one encoder in ``pieces`` pieces of random sizes."""
    encoder = ColorEncoder(error, device=device)
    cuts = np.sort(np.random.default_rng(pieces).integers(0, len(rgb) + 1, pieces - 1))
    for piece in np.split(rgb, cuts):
        encoder.add(piece)
    assert encoder.count == len(rgb)
    data = encoder.finish()
    assert encoder.encode_seconds >= 0
    return data


def assert_within(rgb: NDArray[np.uint8], data: bytes, error: int) -> None:
    stream = colors.ColorStream.parse(data)
    assert stream.count == len(rgb)
    assert stream.max_error == error
    decoded = colors.decode(data)
    diff = np.abs(decoded.astype(np.int16) - rgb.astype(np.int16))
    assert int(diff.max(initial=0)) <= error


SEQUENCES = {"smooth": smooth, "noisy": noisy, "textured": textured}


@pytest.mark.parametrize("error", ERRORS)
@pytest.mark.parametrize("kind", sorted(SEQUENCES))
def test_within_the_error(device: Device, kind: str, error: int) -> None:
    rgb = SEQUENCES[kind](3 * CHUNK + 123)
    assert_within(rgb, encode(rgb, error, device), error)


@pytest.mark.parametrize("n", [0, 1, 2, 3, CHUNK - 1, CHUNK, CHUNK + 1, 2 * CHUNK + 7])
@pytest.mark.parametrize("error", [0, 4])
def test_edge_sizes(device: Device, n: int, error: int) -> None:
    rgb = textured(n, seed=n)
    data = encode(rgb, error, device)
    assert_within(rgb, data, error)
    assert len(data) == len(encode(rgb, error, device, pieces=7))


@pytest.mark.parametrize("error", [0, 3, 255])
def test_uniform_and_extreme_colours(device: Device, error: int) -> None:
    n = CHUNK + 50
    flat = np.full((n, 3), 37, dtype=np.uint8)
    extremes = np.where(np.random.default_rng(4).random((n, 3)) < 0.5, 0, 255).astype(np.uint8)
    black_white = np.repeat(np.array([[0, 0, 0], [255, 255, 255]], np.uint8), n // 2, axis=0)
    ramp = np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(-1, 3)
    for rgb in (flat, extremes, black_white, ramp, np.tile(ramp[::-1], (20, 1))):
        data = encode(rgb, error, device)
        assert_within(rgb, data, error)
    # one colour: one block a chunk, no weights
    stream = colors.ColorStream.parse(encode(flat, error, device))
    assert stream.blocks == 2
    assert np.all(stream.modes == 0)


@pytest.mark.parametrize("error", [0, 4, 8])
def test_same_bytes_whatever_the_pieces(device: Device, error: int) -> None:
    rgb = np.concatenate([textured(5000), noisy(700), smooth(6000)])
    whole = encode(rgb, error, device)
    assert encode(rgb, error, device) == whole  # deterministic
    for pieces in (2, 13, 400):
        assert encode(rgb, error, device, pieces) == whole
    small = ColorEncoder(error, device=device, batch_chunks=1)
    for lo in range(0, len(rgb), 999):
        small.add(rgb[lo : lo + 999])
    small.add(rgb[:0])
    assert small.finish() == whole


@pytest.mark.parametrize("error", [0, 4])
def test_one_colour_batches_as_the_kernel_writes_them(device: Device, error: int) -> None:
    """A batch of one colour is written on the host, one in a batch with other colours by
    the kernel: the same bytes (and the one-colour chunks one block each)."""
    flat = np.full((3 * CHUNK, 3), (200, 17, 93), dtype=np.uint8)
    rgb = np.concatenate([flat, textured(CHUNK + 77), flat[: CHUNK + 5]])
    host = ColorEncoder(error, device=device, batch_chunks=1)  # batches 0-2, 5: one colour
    host.add(rgb)
    kernel = ColorEncoder(error, device=device, batch_chunks=8)  # one batch: all mixed
    kernel.add(rgb)
    data = host.finish()
    assert data == kernel.finish()
    assert_within(rgb, data, error)
    stream = colors.ColorStream.parse(data)
    per_chunk = np.bincount(stream.starts // CHUNK)
    assert list(per_chunk[[0, 1, 2, 5]]) == [1, 1, 1, 1]
    assert per_chunk[3] > 1


@pytest.mark.parametrize(("kind", "error"), [("smooth", 4), ("textured", 4), ("textured", 8)])
def test_no_bigger_than_the_reference_encoder(device: Device, kind: str, error: int) -> None:
    """svdag.colors.encode's greedy blocks: the kernel's are at most 3 % larger (they are
    smaller on these data; the benchmark prints the figures)."""
    rgb = SEQUENCES[kind](3000)  # (the reference encoder is slow)
    ours = encode(rgb, error, device)
    reference = colors.encode(rgb, error)
    assert len(ours) <= 1.03 * len(reference), (len(ours), len(reference))


def test_bad_input(device: Device) -> None:
    for error in (-1, 256, True, 1.5):
        with pytest.raises(ValueError, match="max_error"):
            ColorEncoder(error, device=device)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="batch_chunks"):
        ColorEncoder(0, device=device, batch_chunks=0)
    encoder = ColorEncoder(2, device=device)
    for bad in (np.zeros((4, 3), np.int32), np.zeros((4, 4), np.uint8), np.zeros(3, np.uint8)):
        with pytest.raises(ValueError, match=r"\(k, 3\) uint8"):
            encoder.add(bad)  # type: ignore[arg-type]
    encoder.add(np.zeros((5, 3), np.uint8))
    assert colors.decode(encoder.finish()).shape == (5, 3)
    with pytest.raises(ValueError, match="finished"):
        encoder.add(np.zeros((1, 3), np.uint8))
    with pytest.raises(ValueError, match="finished"):
        encoder.finish()


def test_the_kernels_reciprocals_divide_exactly() -> None:
    """color_encode.cl decodes a level as (x * RECIP24[b]) >> 24 for x < 2^16: exactly
    x // (2^b - 1), the decoder's division, for every x and b."""
    table = re.search(r"RECIP24\[[^]]*\] = \{([^}]*)\}", kernel_source("color_encode"))
    assert table is not None
    recip = [int(v) for v in table.group(1).split(",")]
    x = np.arange(1 << 16, dtype=np.int64)
    for bits in range(1, 9):
        d = (1 << bits) - 1
        assert recip[bits] == -(-(1 << 24) // d)
        assert np.array_equal((x * recip[bits]) >> 24, x // d)
