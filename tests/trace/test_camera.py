"""tracer.camera (the one camera of render.png and the viewer), framing by the set voxels'
box, and anti-aliasing samples."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag.grid import Grid
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.tracer import camera, render
from svdag_service.tracer.view import View, default_samples


def small_block(depth: int = 6) -> bytes:
    """A 6 x 4 x 2 block of voxels in a corner of a 2^depth grid."""
    ijk = np.argwhere(np.ones((6, 4, 2), dtype=bool)) + np.array([3, 5, 7])
    return svdag_format.encode(
        dag_from_voxels(ijk, depth), voxels=len(ijk), origin=(0.0, 0.0, 0.0), voxel_size=1.0
    )


def test_grid_framing_is_the_sphere_around_the_grid() -> None:
    where = camera.orbit(64, ((3, 5, 7), (9, 9, 9)), "grid", 30.0, 20.0, 40.0)
    assert where.centre == (32.0, 32.0, 32.0)
    assert where.distance == pytest.approx(math.sqrt(3) * 32 / math.sin(math.radians(20)) * 1.02)
    # An empty box frames the grid.
    assert camera.orbit(64, ((0, 0, 0), (0, 0, 0)), "box", 0.0, 0.0, 40.0) == camera.orbit(
        64, None, "grid", 0.0, 0.0, 40.0
    )
    with pytest.raises(ValueError, match="framing"):
        camera.orbit(64, None, "tight", 0.0, 0.0, 40.0)


@pytest.mark.parametrize(("azimuth", "elevation", "aspect"), [(30, 20, 2.0), (-100, 80, 0.5)])
def test_box_framing_just_fits_the_box_corners(
    azimuth: float, elevation: float, aspect: float
) -> None:
    box = ((3, 5, 7), (9, 9, 9))
    where = camera.orbit(64, box, "box", azimuth, elevation, 40.0, aspect)
    assert where.centre == (6.0, 7.0, 8.0)
    # Every corner projects inside the picture; without the margin the widest one is on its
    # edge.
    assert 0.9 < extent(where, box, aspect) < 1.0
    tight = dataclasses.replace(where, distance=where.distance / camera.BOX_MARGIN)
    assert extent(tight, box, aspect) == pytest.approx(1.0, rel=1e-9)


def extent(where: camera.Orbit, box: camera.Box, aspect: float) -> float:
    """The largest |u| or |v| (the picture is -1..1) of the box's corners from ``where``."""
    c = camera.basis(where, round(100 * aspect), 100, 64)
    f, r, u, eye = (np.array(v) for v in (c.forward, c.right, c.up, c.eye))
    most = 0.0
    for corner in itertools.product(*zip(*box, strict=True)):
        rel = np.array(corner, dtype=float) - eye
        depth = float(rel @ f)
        assert depth > 0
        x = float(rel @ r) / float(r @ r) / depth
        y = float(rel @ u) / float(u @ u) / depth
        most = max(most, abs(x), abs(y))
    return most


def test_basis_is_orthogonal_and_the_eye_looks_at_the_centre() -> None:
    where = camera.orbit(64, ((3, 5, 7), (9, 9, 9)), "box", 30.0, 20.0, 40.0)
    c = camera.basis(where, 200, 100, 64)
    f, r, u = (np.array(v) for v in (c.forward, c.right, c.up))
    assert np.linalg.norm(f) == pytest.approx(1.0)
    assert float(f @ r) == pytest.approx(0.0, abs=1e-12)
    assert float(f @ u) == pytest.approx(0.0, abs=1e-12)
    tan = math.tan(math.radians(20.0))
    assert np.linalg.norm(u) == pytest.approx(tan)
    assert np.linalg.norm(r) == pytest.approx(2 * tan)
    np.testing.assert_allclose(np.array(c.eye) + where.distance * f, where.centre, atol=1e-9)
    assert np.linalg.norm(c.light) == pytest.approx(1.0)


def test_box_framing_fills_more_of_the_picture() -> None:
    data = small_block()
    args = (64, 48, 30.0, 25.0, 40.0)
    empty = render.render_rgb(
        svdag_format.encode(
            dag_from_voxels(np.zeros((0, 3), dtype=np.int64), 6),
            voxels=0,
            origin=(0.0, 0.0, 0.0),
            voxel_size=1.0,
        ),
        *args,
        shadows=False,
    )
    covered = {}
    for framing in ("grid", "box"):
        img = render.render_rgb(data, *args, shadows=False, framing=framing)
        covered[framing] = float(np.any(img != empty, axis=2).mean())
    assert covered["grid"] < 0.02
    assert covered["box"] > 0.15


def test_camera_floats_follow_the_camera_model() -> None:
    grid = Grid((0.0, 0.0, 0.0), 1.0, 6)
    box = ((3, 5, 7), (9, 9, 9))
    cam = render.camera(grid, 80, 60, 10.0, 50.0, 30.0, box, "box")
    c = camera.basis(camera.orbit(64, box, "box", 10.0, 50.0, 30.0), 80, 60, 64)
    np.testing.assert_array_equal(cam[0:3], np.array(c.eye, dtype=np.float32))
    np.testing.assert_array_equal(cam[12:15], np.array(c.light, dtype=np.float32))


def test_one_sample_is_the_plain_render_and_more_smooth_the_edges() -> None:
    data = small_block()
    args = (64, 48, 30.0, 25.0, 40.0)
    plain = render.render_rgb(data, *args, shadows=True, framing="box")
    one = render.render_rgb(data, *args, shadows=True, samples=1, framing="box")
    np.testing.assert_array_equal(plain, one)
    smooth = render.render_rgb(data, *args, shadows=True, samples=8, framing="box")
    assert smooth.shape == plain.shape
    # Anti-aliased edges take colours between face and background: more distinct colours.
    colours = (len(np.unique(img.reshape(-1, 3), axis=0)) for img in (plain, smooth))
    assert next(colours) < next(colours)
    # Away from edges nothing moves much: the mean colour stays close.
    assert abs(float(plain.mean()) - float(smooth.mean())) < 3.0


def test_jitter_offsets_stay_inside_the_pixel() -> None:
    assert render.jitter(1).tolist() == [[0.0, 0.0]]
    offsets = render.jitter(16)
    assert offsets.shape == (16, 2)
    assert np.all(np.abs(offsets) < 0.5)
    assert len({tuple(o) for o in offsets.tolist()}) == 16


def test_view_counts_samples_and_checks_them() -> None:
    assert View(10, 10, samples=4, shadows=True).rays == 10 * 10 * 4 * 2
    with pytest.raises(ValueError, match="samples"):
        View(samples=0)
    with pytest.raises(ValueError, match="framing"):
        View(framing="tight")
    assert default_samples(640, 480, 2, 100_000_000) == 4
    assert default_samples(4096, 4096, 1, 10**9) == 1
    assert default_samples(1000, 1000, 2, 4_000_000) == 2
