"""svdag.DAG's colours: colors(), raycast(colors=True), version 2 files through the DAG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG, colors
from svdag.voxel_order import depth_first_key
from svdag_service.builder.reduce import dag_from_voxels
from tests.client.client_helpers import dag_of, random_grid

ORIGIN = (-1.25, 3.0, 0.5)
SIZE = 0.125


def paint(voxels: NDArray[np.int64]) -> NDArray[np.uint8]:
    """(n, 3) uint8: a colour that is a function of each voxel's position, smooth enough
    for blocks to share endpoints and varied enough that wrong voxels show."""
    v = voxels.astype(np.int64)
    rgb = np.stack([8 * v[:, 0] + v[:, 2], 255 - 8 * v[:, 1], 4 * (v[:, 0] + v[:, 1] + v[:, 2])])
    out: NDArray[np.uint8] = (rgb.T % 256).astype(np.uint8)
    return out


def colored_dag(
    dense: NDArray[np.bool_], max_error: int, origin: tuple[float, float, float] = ORIGIN
) -> DAG:
    """The DAG of a dense (N, N, N) grid, each voxel coloured ``paint`` of its position."""
    depth = dense.shape[0].bit_length() - 1
    voxels = np.argwhere(dense)
    ordered = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
    stream = colors.encode(paint(ordered), max_error)
    return DAG.from_nodes(
        dag_from_voxels(voxels, depth), origin=origin, voxel_size=SIZE, colors=stream
    )


@pytest.fixture(scope="module")
def grid() -> NDArray[np.bool_]:
    return random_grid(np.random.default_rng(21), 5, 0.15)


@pytest.fixture(scope="module")
def lossless(grid: NDArray[np.bool_]) -> DAG:
    return colored_dag(grid, 0)


@pytest.fixture(scope="module")
def lossy(grid: NDArray[np.bool_]) -> DAG:
    return colored_dag(grid, 8)


def test_lossless_colours_are_the_painted_ones(lossless: DAG, grid: NDArray[np.bool_]) -> None:
    voxels = np.argwhere(grid)
    np.random.default_rng(0).shuffle(voxels)
    assert lossless.has_colors
    assert lossless.version == 2
    np.testing.assert_array_equal(lossless.colors(voxels), paint(voxels))


@pytest.mark.parametrize("depth", [2, 3, 6])
def test_every_depth(depth: int) -> None:
    dense = random_grid(np.random.default_rng(depth), depth, 0.3 if depth < 6 else 0.01)
    dag = colored_dag(dense, 0)
    voxels = np.argwhere(dense)
    np.testing.assert_array_equal(dag.colors(voxels), paint(voxels))


def test_every_voxel_within_the_bound(lossy: DAG, grid: NDArray[np.bool_]) -> None:
    voxels = np.argwhere(grid)
    got = lossy.colors(voxels).astype(np.int16)
    assert int(np.abs(got - paint(voxels).astype(np.int16)).max()) <= 8
    assert lossy.stats["colors"]["max_error"] == 8


def test_shapes_and_integer_types(lossless: DAG, grid: NDArray[np.bool_]) -> None:
    voxels = np.argwhere(grid)[:12]
    expected = paint(voxels)
    assert lossless.colors(voxels.astype(np.uint16)).dtype == np.uint8
    np.testing.assert_array_equal(lossless.colors(voxels.astype(np.int32)), expected)
    np.testing.assert_array_equal(lossless.colors(voxels.tolist()), expected)
    np.testing.assert_array_equal(
        lossless.colors(voxels.reshape(3, 4, 3)), expected.reshape(3, 4, 3)
    )
    assert lossless.colors(np.zeros((0, 3), np.int64)).shape == (0, 3)


def test_unset_voxels_are_named(lossless: DAG, grid: NDArray[np.bool_]) -> None:
    unset = np.argwhere(~grid)[5]
    voxels = np.vstack([np.argwhere(grid)[:3], unset, np.argwhere(~grid)[9]])
    i, j, k = unset.tolist()
    with pytest.raises(ValueError, match=rf"^voxel \({i}, {j}, {k}\) is not set$"):
        lossless.colors(voxels)


def test_bad_voxel_arrays(lossless: DAG) -> None:
    with pytest.raises(ValueError, match=r"voxel \(32, 0, 0\) is outside the 32\^3 grid"):
        lossless.colors([[1, 1, 1], [32, 0, 0]])
    with pytest.raises(ValueError, match="outside"):
        lossless.colors([[-1, 0, 0]])
    with pytest.raises(ValueError, match="integer"):
        lossless.colors(np.array([[1.0, 2.0, 3.0]]))
    with pytest.raises(ValueError, match="shape"):
        lossless.colors([1, 2])


def test_raycast_colours_are_those_of_the_hit_voxels(lossless: DAG) -> None:
    rng = np.random.default_rng(5)
    n = 2000
    centre = np.array(ORIGIN) + SIZE * 16
    origins = centre + rng.normal(size=(n, 3)) * SIZE * 40
    directions = centre + rng.normal(size=(n, 3)) * SIZE * 8 - origins
    t, voxel, color = lossless.raycast(origins, directions, colors=True)
    t_plain, voxel_plain = lossless.raycast(origins, directions)
    np.testing.assert_array_equal(t, t_plain)
    np.testing.assert_array_equal(voxel, voxel_plain)
    hit = voxel[:, 0] >= 0
    assert 0 < hit.sum() < n
    assert color.dtype == np.uint8
    assert color.shape == (n, 3)
    np.testing.assert_array_equal(color[hit], lossless.colors(voxel[hit]))
    np.testing.assert_array_equal(color[hit], paint(voxel[hit]))
    assert not color[~hit].any()


def test_raycast_broadcasts_colours(lossless: DAG) -> None:
    origins = np.array(ORIGIN) - 1.0
    directions = np.random.default_rng(2).random((4, 5, 3)) + 0.5
    _t, voxel, color = lossless.raycast(origins, directions, colors=True)
    assert color.shape == voxel.shape == (4, 5, 3)


def test_without_colours(grid: NDArray[np.bool_]) -> None:
    plain = dag_of(grid, ORIGIN, SIZE)
    assert not plain.has_colors
    assert plain.color_stream is None
    assert plain.version == 1
    assert "colors" not in plain.stats
    with pytest.raises(ValueError, match="no colours"):
        plain.colors([[0, 0, 0]])
    with pytest.raises(ValueError, match="no colours"):
        plain.raycast([[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], colors=True)


def test_colours_survive_save_and_load(lossy: DAG, grid: NDArray[np.bool_], tmp_path: Path) -> None:
    target = tmp_path / "c.svdag"
    lossy.save(target)
    again = DAG.load(target)
    assert again.to_bytes() == lossy.to_bytes()
    assert again.color_stream == lossy.color_stream
    voxels = np.argwhere(grid)
    np.testing.assert_array_equal(again.colors(voxels), lossy.colors(voxels))
    assert again.stats == lossy.stats


def test_stats_carry_the_stream(lossless: DAG) -> None:
    stream = lossless.color_stream
    assert stream is not None
    figures = lossless.stats["colors"]
    parsed = colors.ColorStream.parse(stream)
    assert figures == {
        "count": lossless.voxels,
        "bytes": len(stream),
        "bits_per_voxel": 8 * len(stream) / lossless.voxels,
        "max_error": 0,
        "blocks": parsed.blocks,
    }
    assert lossless.stats["dag_bytes"] == lossless.nbytes
    assert "colors" in repr(lossless)


def test_empty_grid_with_colours() -> None:
    dag = colored_dag(np.zeros((8, 8, 8), bool), 0)
    assert dag.has_colors
    assert dag.voxels == 0
    assert dag.stats["colors"]["count"] == 0
    assert dag.colors(np.zeros((0, 3), np.int64)).shape == (0, 3)
    with pytest.raises(ValueError, match=r"voxel \(1, 2, 3\) is not set"):
        dag.colors([[1, 2, 3]])
    _t, voxel, color = dag.raycast([[-1.0, 4.0, 4.0]], [[1.0, 0.0, 0.0]], colors=True)
    assert (voxel == -1).all()
    assert not color.any()
