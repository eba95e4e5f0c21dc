"""The colour stream (svdag.colors): lossless and bounded-error round trips, random access,
hostile streams."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from svdag import FormatError, colors

PROPERTY = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)


def _random(count: int, seed: int = 1) -> NDArray[np.uint8]:
    return np.random.default_rng(seed).integers(0, 256, (count, 3), dtype=np.uint8)


def _gradient(count: int) -> NDArray[np.uint8]:
    t = np.linspace(0.0, 1.0, count)
    rgb = np.stack([20 + 200 * t, 240 - 180 * t, 128 + 60 * np.sin(6 * t)], axis=1)
    out: NDArray[np.uint8] = np.rint(rgb).astype(np.uint8)
    return out


def _flat(count: int) -> NDArray[np.uint8]:
    return np.tile(np.array([[12, 200, 77]], dtype=np.uint8), (count, 1))


def _worst_error(data: bytes, rgb: NDArray[np.uint8]) -> int:
    decoded = colors.decode(data).astype(np.int16)
    return int(np.abs(decoded - rgb.astype(np.int16)).max())


@pytest.mark.parametrize("make", [_random, _gradient, _flat])
@pytest.mark.parametrize("count", [1, 2, 3, 700, 5000])
def test_lossless_round_trip(make: object, count: int) -> None:
    rgb = make(count)  # type: ignore[operator]
    decoded = colors.decode(colors.encode(rgb, 0))
    np.testing.assert_array_equal(decoded, rgb)


def test_round_trip_across_chunks() -> None:
    """Data longer than a chunk (4096 voxels): flat, gradient and noisy runs mixed."""
    rgb = np.concatenate([_flat(5000), _gradient(4000), _random(3000), _gradient(2500)])
    for error in (0, 3):
        data = colors.encode(rgb, error)
        assert _worst_error(data, rgb) <= error


def test_flat_is_small() -> None:
    data = colors.encode(_flat(100_000), 0)
    assert 8 * len(data) / 100_000 < 0.2


def test_noise_costs_about_raw() -> None:
    stats = colors.measure(_random(6000), colors.encode(_random(6000), 0))
    assert stats.max_error == 0
    assert stats.bits_per_voxel < 24.5


def test_gradient_compresses_with_error() -> None:
    rgb = _gradient(8000)
    lossless = colors.measure(rgb, colors.encode(rgb, 0))
    lossy = colors.measure(rgb, colors.encode(rgb, 8))
    assert lossy.bits_per_voxel < lossless.bits_per_voxel
    assert lossy.bits_per_voxel < 4


def _smooth_noisy(count: int, seed: int, amplitude: int) -> NDArray[np.uint8]:
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.integers(-3, 4, (count, 3)), axis=0) + 128
    jitter = rng.integers(-amplitude, amplitude + 1, (count, 3))
    out: NDArray[np.uint8] = np.clip(walk + jitter, 0, 255).astype(np.uint8)
    return out


@PROPERTY
@given(
    count=st.integers(1, 1500),
    seed=st.integers(0, 2**32 - 1),
    amplitude=st.integers(0, 40),
    error=st.sampled_from([1, 4, 8, 16]),
)
def test_error_bound_on_every_voxel(count: int, seed: int, amplitude: int, error: int) -> None:
    rgb = _smooth_noisy(count, seed, amplitude)
    data = colors.encode(rgb, error)
    assert _worst_error(data, rgb) <= error


@PROPERTY
@given(count=st.integers(1, 600), seed=st.integers(0, 2**32 - 1), amplitude=st.integers(0, 40))
def test_lossless_property(count: int, seed: int, amplitude: int) -> None:
    rgb = _smooth_noisy(count, seed, amplitude)
    np.testing.assert_array_equal(colors.decode(colors.encode(rgb, 0)), rgb)


@pytest.mark.parametrize("error", [0, 4])
def test_decode_at_matches_decode(error: int) -> None:
    rgb = np.concatenate([_gradient(3000), _random(1500), _flat(5000)])
    data = colors.encode(rgb, error)
    everything = colors.decode(data)
    indices = np.random.default_rng(5).integers(0, len(rgb), 2000)
    np.testing.assert_array_equal(colors.decode_at(data, indices), everything[indices])
    stream = colors.ColorStream.parse(data)
    ends = stream.colors_at(np.array([0, len(rgb) - 1]))
    np.testing.assert_array_equal(ends, everything[[0, -1]])


def test_decode_at_rejects_bad_indices() -> None:
    data = colors.encode(_gradient(10), 0)
    with pytest.raises(ValueError, match="voxel index 10 is out of range"):
        colors.decode_at(data, np.array([3, 10]))
    with pytest.raises(ValueError, match="voxel index -1"):
        colors.decode_at(data, np.array([-1]))


def test_empty() -> None:
    data = colors.encode(np.zeros((0, 3), dtype=np.uint8), 0)
    assert colors.decode(data).shape == (0, 3)
    assert colors.decode_at(data, np.zeros(0, dtype=np.int64)).shape == (0, 3)
    stats = colors.measure(np.zeros((0, 3), dtype=np.uint8), data)
    assert (stats.count, stats.bits_per_voxel, stats.max_error) == (0, 0.0, 0)


def test_stats() -> None:
    rgb = _gradient(3000)
    data = colors.encode(rgb, 4)
    stats = colors.measure(rgb, data)
    assert stats.count == 3000
    assert stats.bytes == len(data)
    assert stats.bits_per_voxel == pytest.approx(8 * len(data) / 3000)
    assert stats.max_error <= 4
    assert stats.as_dict()["blocks"] == stats.blocks


def test_encoder_is_deterministic() -> None:
    rgb = _smooth_noisy(3000, 9, 10)
    assert colors.encode(rgb, 4) == colors.encode(rgb.copy(), 4)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((4, 3), dtype=np.int32), np.zeros((4, 4), dtype=np.uint8), np.zeros(3, np.uint8)],
)
def test_encode_rejects_bad_colors(bad: NDArray[np.generic]) -> None:
    with pytest.raises(ValueError, match=r"\(n, 3\) uint8"):
        colors.encode(bad, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("error", [-1, 256])
def test_encode_rejects_bad_error(error: int) -> None:
    with pytest.raises(ValueError, match=r"max_error must be 0\.\.255"):
        colors.encode(_flat(3), error)


# --- hostile streams -----------------------------------------------------------------------

SMALL = colors.encode(np.concatenate([_gradient(40), _random(9), _flat(30)]), 2)


def test_small_stream_has_every_section() -> None:
    stream = colors.ColorStream.parse(SMALL)
    assert stream.blocks >= 3
    assert set(stream.modes.tolist()) & {colors.RAW_MODE}


@pytest.mark.parametrize("cut", range(len(SMALL)))
def test_truncated_at_every_byte(cut: int) -> None:
    with pytest.raises(FormatError, match="colour stream"):
        colors.decode(SMALL[:cut])


def test_trailing_bytes() -> None:
    with pytest.raises(FormatError, match="needs exactly"):
        colors.decode(SMALL + b"\0")


def _with_header(data: bytes, count: int, blocks: int, weight_bits: int) -> bytes:
    return data[:8] + struct.pack("<3Q", count, blocks, weight_bits) + data[32:]


@pytest.mark.parametrize(
    ("count", "blocks", "weight_bits"),
    [
        (2**63, 2**63, 0),
        (2**64 - 1, 2**64 - 1, 2**64 - 1),
        (10**12, 10**9, 10**10),
        (1, 0, 0),
        (5, 6, 0),
        (5, 1, 24 * 5 + 1),
    ],
)
def test_counts_too_large_or_inconsistent(count: int, blocks: int, weight_bits: int) -> None:
    with pytest.raises(FormatError, match="colour stream"):
        colors.decode(_with_header(SMALL, count, blocks, weight_bits))


@pytest.mark.parametrize(
    ("offset", "value", "message"),
    [
        (0, b"XVCC", "not a colour stream"),
        (4, b"\x02", "version 2"),
        (5, b"\x00", "chunk_log2 0"),
        (5, b"\x0d", "chunk_log2 13"),
        (7, b"\x01", "reserved 1"),
    ],
)
def test_bad_header_fields(offset: int, value: bytes, message: str) -> None:
    data = SMALL[:offset] + value + SMALL[offset + len(value) :]
    with pytest.raises(FormatError, match=message):
        colors.decode(data)


def test_not_bytes() -> None:
    with pytest.raises(FormatError, match="is bytes"):
        colors.ColorStream.parse("SVCC")  # type: ignore[arg-type]


def _tables_end(data: bytes) -> int:
    count: int = struct.unpack("<Q", data[8:16])[0]
    chunks = -(-count // (1 << data[5]))
    return 32 + 8 * (2 * chunks + 1)


def test_bad_chunk_table() -> None:
    data = bytearray(SMALL)
    data[32:40] = struct.pack("<Q", 1)
    with pytest.raises(FormatError, match="chunk table"):
        colors.decode(bytes(data))


def test_every_flipped_bit_is_caught_or_decodes() -> None:
    """Any single flipped bit gives a FormatError or a stream that still decodes (the
    .svdag container's checksum is what catches those); a flip in the chunk tables or
    the magic, version and chunk size is always caught."""
    for bit in range(8 * len(SMALL)):
        data = bytearray(SMALL)
        data[bit // 8] ^= 1 << (bit % 8)
        try:
            decoded = colors.decode(bytes(data))
        except FormatError:
            continue
        assert decoded.shape[1] == 3
        assert bit >= 48, bit
        assert not 256 <= bit < 8 * _tables_end(SMALL), bit


def test_invalid_mode() -> None:
    stream = colors.ColorStream.parse(SMALL)
    k = SMALL[5]
    mode_bit = 8 * _tables_end(SMALL) + 2 * k + 5  # the first record's mode field
    data = bytearray(SMALL)
    for i in range(4):  # mode 15
        data[(mode_bit + i) // 8] |= 1 << ((mode_bit + i) % 8)
    assert stream.modes[0] != 15
    with pytest.raises(FormatError, match="invalid mode 15"):
        colors.decode(bytes(data))
