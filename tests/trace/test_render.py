"""render.py: PNG pictures traced by the render passes and trace_rays_simd."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.tracer import render
from svdag_service.tracer import tracing as trace
from svdag_service.tracer.view import View


def read_png(data: bytes) -> np.ndarray:
    """Decode the PNGs render.png_bytes writes (8-bit RGB, filter 0): (h, w, 3) uint8."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}  # type: tuple[int, dict[bytes, bytes]]
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + body)
        chunks.setdefault(kind, b"")
        chunks[kind] += body
        pos += 12 + length
    width, height, bits, color, _, _, _ = struct.unpack(">IIBBBBB", chunks[b"IHDR"])
    assert (bits, color) == (8, 2)
    assert b"IEND" in chunks
    raw = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), dtype=np.uint8)
    rows = raw.reshape(height, 1 + 3 * width)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(height, width, 3)


def scene(depth: int = 5) -> bytes:
    """A floor slab (y = 0) with a block standing on it, in a 2^depth grid."""
    n = 1 << depth
    grid = np.zeros((n, n, n), dtype=bool)
    grid[:, 0, :] = True
    grid[n // 3 : n // 2, 1 : n // 2, n // 3 : n // 2] = True
    ijk = np.argwhere(grid)
    return svdag_format.encode(
        dag_from_voxels(ijk, depth), voxels=len(ijk), origin=(0.0, 0.0, 0.0), voxel_size=1.0
    )


def background_mask(img: np.ndarray, empty: np.ndarray) -> np.ndarray:
    return np.asarray(np.all(img == empty, axis=2))


def test_png_and_hits_match_the_tracer() -> None:
    data = scene()
    w, h = 96, 64
    img = read_png(
        render.render_png(data, View(w, h, 30.0, 25.0, 50.0, shadows=False, ao=0, framing="grid"))
    )
    assert img.shape == (h, w, 3)
    # Background pixels are exactly the rays the tracer misses (silhouette ties aside).
    empty_data = svdag_format.encode(
        dag_from_voxels(np.zeros((0, 3), dtype=np.int64), 5),
        voxels=0,
        origin=(0.0, 0.0, 0.0),
        voxel_size=1.0,
    )
    empty = render.render_rgb(empty_data, w, h, 30.0, 25.0, 50.0, shadows=False)
    grid = Grid.from_header(svdag_format.decode(data).header)
    o, d = render.camera_rays(grid, w, h, 30.0, 25.0, 50.0)
    missed = np.isinf(trace.trace_grid(data, o, d).t).reshape(h, w)
    agree = background_mask(img, empty) == missed
    assert agree.mean() > 0.995
    assert 0.1 < missed.mean() < 0.9
    # Faces of different axes get different shades.
    assert len(np.unique(img[~missed].reshape(-1, 3), axis=0)) >= 3


def test_shadows_and_ao_only_darken() -> None:
    data = scene()
    args = (80, 80, 40.0, 35.0, 45.0)
    plain = render.render_rgb(data, *args, shadows=False, ao=0).astype(int)
    shadowed = render.render_rgb(data, *args, shadows=True, ao=0).astype(int)
    occluded = render.render_rgb(data, *args, shadows=False, ao=16).astype(int)
    assert np.all(shadowed <= plain)
    assert (shadowed < plain).any(axis=2).sum() > 20
    assert np.all(occluded <= plain)
    assert (occluded < plain).any(axis=2).sum() > 100
    # Deterministic.
    again = render.render_rgb(data, *args, shadows=False, ao=16).astype(int)
    np.testing.assert_array_equal(again, occluded)


def test_slices_give_the_same_picture(monkeypatch: pytest.MonkeyPatch) -> None:
    """A picture traced a few pixels at a time is the picture traced at once."""
    data = scene()
    args = (37, 29, 40.0, 35.0, 45.0)
    whole = render.render_rgb(data, *args, shadows=True, ao=3)
    monkeypatch.setattr(render, "SLICE_RAYS", 97)  # 24 pixels a slice, the last one short
    np.testing.assert_array_equal(render.render_rgb(data, *args, shadows=True, ao=3), whole)
    monkeypatch.setattr(render, "SLICE_RAYS", 1)  # one pixel a slice
    np.testing.assert_array_equal(render.render_rgb(data, *args, shadows=True, ao=3), whole)


def test_views_from_above_and_below() -> None:
    data = scene(4)
    for elevation in (90.0, -90.0):
        img = render.render_rgb(data, 32, 32, 10.0, elevation, 60.0, shadows=True, ao=2)
        assert img.shape == (32, 32, 3)
    # From straight above the floor fills the middle of the picture.
    top = render.render_rgb(data, 32, 32, 0.0, 90.0, 60.0, shadows=False)
    side = render.render_rgb(
        svdag_format.encode(
            dag_from_voxels(np.zeros((0, 3), dtype=np.int64), 4),
            voxels=0,
            origin=(0.0, 0.0, 0.0),
            voxel_size=1.0,
        ),
        32,
        32,
        0.0,
        90.0,
        60.0,
    )
    assert not np.array_equal(top[16, 16], side[16, 16])


@pytest.mark.parametrize(
    ("width", "height", "azimuth", "elevation", "fov", "ao"),
    [
        (0, 10, 0.0, 0.0, 40.0, 0),
        (10, 4097, 0.0, 0.0, 40.0, 0),
        (10, 10, float("nan"), 0.0, 40.0, 0),
        (10, 10, 0.0, 91.0, 40.0, 0),
        (10, 10, 0.0, 0.0, 0.0, 0),
        (10, 10, 0.0, 0.0, 180.0, 0),
        (10, 10, 0.0, 0.0, 40.0, -1),
        (10, 10, 0.0, 0.0, 40.0, 1000),
    ],
)
def test_bad_values(
    width: int, height: int, azimuth: float, elevation: float, fov: float, ao: int
) -> None:
    with pytest.raises(ValueError, match=r"^bad "):
        render.render_png(scene(3), View(width, height, azimuth, elevation, fov, True, ao))
