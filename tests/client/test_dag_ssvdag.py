"""svdag.DAG reads an SSVDAG file (docs/format.md, the ssvdag encoding): the same answers
as the plain DAG of the same voxels, from bytes and from a mapped path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from svdag import DAG, FormatError, colors, ssvdag
from svdag import format as svdag_format
from svdag.nodes import DagNodes
from svdag.voxel_order import depth_first_key
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.builder.ssvdag_encode import encode_ssvdag
from svdag_service.builder.symmetry import reduce_symmetric
from tests.client.client_helpers import random_grid

ORIGIN = (-1.25, 3.0, 0.5)
SIZE = 0.125


def both(nodes: DagNodes) -> tuple[DAG, bytes]:
    """The plain DAG of ``nodes`` and the SSVDAG file of the same voxels and grid."""
    plain = DAG.from_nodes(nodes, origin=ORIGIN, voxel_size=SIZE)
    sym = encode_ssvdag(
        reduce_symmetric(nodes), voxels=nodes.voxel_count(), origin=ORIGIN, voxel_size=SIZE
    )
    return plain, sym


def rays(rng: np.random.Generator, dag: DAG, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays from outside and inside the grid's box toward random points of it."""
    side = SIZE * dag.resolution
    lo = np.asarray(ORIGIN)
    origins = lo + rng.uniform(-0.5, 1.5, size=(n, 3)) * side
    targets = lo + rng.uniform(0.0, 1.0, size=(n, 3)) * side
    directions = targets - origins
    directions[: n // 8, 1] = 0.0  # axis-parallel components
    return origins, directions


def assert_same_answers(plain: DAG, other: DAG, rng: np.random.Generator) -> None:
    assert other.depth == plain.depth
    assert other.voxels == plain.voxels
    assert other.voxel_count() == plain.voxel_count()
    assert np.array_equal(other.to_dense(), plain.to_dense())
    n = plain.resolution
    box = ((n // 4, 0, n // 3), (n, n // 2 + 1, n))
    assert other.voxel_count(box) == plain.voxel_count(box)
    assert np.array_equal(other.to_dense(box), plain.to_dense(box))
    points = np.asarray(ORIGIN) + rng.uniform(-0.1, 1.1, size=(4000, 3)) * SIZE * n
    assert np.array_equal(other.contains(points), plain.contains(points))
    origins, directions = rays(rng, plain, 500)
    t0, v0 = plain.raycast(origins, directions)
    t1, v1 = other.raycast(origins, directions)
    assert np.array_equal(v1, v0)
    assert np.array_equal(t1, t0)
    got = np.concatenate(list(other.iter_voxels()) or [np.zeros((0, 3), np.int64)])
    want = np.concatenate(list(plain.iter_voxels()) or [np.zeros((0, 3), np.int64)])
    assert np.array_equal(got, want)
    assert other.nodes.level_nodes() == plain.nodes.level_nodes()


@pytest.mark.parametrize(("depth", "fill", "seed"), [(2, 0.4, 1), (3, 0.3, 2), (5, 0.2, 3),
                                                     (6, 0.05, 4), (6, 0.9, 5)])  # fmt: skip
def test_random_grids_answer_as_the_plain_dag(
    depth: int, fill: float, seed: int, tmp_path: Path
) -> None:
    rng = np.random.default_rng(seed)
    dense = random_grid(rng, depth, fill)
    plain, data = both(dag_from_voxels(np.argwhere(dense), depth))
    path = tmp_path / "s.svdag"
    path.write_bytes(data)
    for sym in (DAG(data), DAG.load(path), DAG.load(path, validate=True)):
        assert sym.header["encoding"] == "ssvdag"
        assert sym.nbytes == 4 * sym.header["payload_words"]
        assert_same_answers(plain, sym, rng)
    assert DAG.load(path).to_bytes() == data


def test_symmetric_shape_and_the_empty_grid() -> None:
    rng = np.random.default_rng(7)
    n = 32
    ijk = np.indices((n, n, n)).reshape(3, -1).T
    ball = np.sum((ijk - (n - 1) / 2) ** 2, axis=1) < (n / 2.5) ** 2
    for voxels in (ijk[ball], np.zeros((0, 3), dtype=np.int64)):
        plain, data = both(dag_from_voxels(voxels, 5))
        assert_same_answers(plain, DAG(data), rng)


def test_stats_keep_the_encoding_and_name_both_sizes() -> None:
    rng = np.random.default_rng(11)
    dense = random_grid(rng, 6, 0.3)
    dense |= dense[::-1, :, :]  # mirror-symmetric: fewer stored nodes
    nodes = dag_from_voxels(np.argwhere(dense), 6)
    plain, data = both(nodes)
    stats = DAG(data).stats
    assert plain.stats["encoding"] == "svdag"
    assert stats["encoding"] == "ssvdag"
    assert stats["svdag_bytes"] == plain.nbytes == plain.stats["dag_bytes"]
    assert stats["dag_bytes"] == DAG(data).nbytes < plain.nbytes
    assert stats["symmetry_ratio"] == pytest.approx(stats["dag_bytes"] / stats["svdag_bytes"])
    assert stats["svdag_nodes"] == plain.stats["dag_nodes"]
    stored = [lv["nodes"] for lv in DAG(data).header["levels"]]
    assert [lv["dag_nodes"] for lv in stats["levels"]] == stored
    assert stats["dag_nodes"] == sum(stored) < stats["svdag_nodes"]
    assert stats["voxels"] == plain.stats["voxels"]


def test_a_hostile_ssvdag_file_is_a_format_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    dense = random_grid(rng, 5, 0.3)
    _, data = both(dag_from_voxels(np.argwhere(dense), 5))
    bad = data.replace(b'"root_mirror":', b'"root_mirro_":')
    with pytest.raises(FormatError, match="root_mirror"):
        DAG(bad)
    path = tmp_path / "bad.svdag"
    path.write_bytes(bad)
    with pytest.raises(FormatError, match="root_mirror"):
        DAG.load(path)
    f = svdag_format.decode(data)
    with pytest.raises(FormatError, match="not the plain layout"):
        svdag_format.to_nodes(f)


def colored_pair(rng: np.random.Generator, depth: int) -> tuple[DAG, bytes, np.ndarray]:
    """A plain DAG with colours, the SSVDAG file of the same voxels and colours, and the
    voxels in depth-first order."""
    dense = random_grid(rng, depth, 0.4)
    dense |= dense[:, ::-1, :]  # mirror images share stored nodes, not colours
    voxels = np.argwhere(dense)
    ordered = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
    rgb = rng.integers(0, 256, size=(len(ordered), 3), dtype=np.uint8)
    stream = colors.encode(rgb, 0)
    nodes = dag_from_voxels(voxels, depth)
    plain = DAG.from_nodes(nodes, origin=ORIGIN, voxel_size=SIZE, colors=stream)
    sym = encode_ssvdag(
        reduce_symmetric(nodes),
        voxels=nodes.voxel_count(),
        origin=ORIGIN,
        voxel_size=SIZE,
        colors=stream,
    )
    return plain, sym, ordered


def test_colours_through_an_ssvdag_file_are_the_plain_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(17)
    plain, data, ordered = colored_pair(rng, 5)
    path = tmp_path / "c.svdag"
    path.write_bytes(data)
    for sym in (DAG(data), DAG.load(path)):
        assert sym.has_colors
        assert sym.color_stream == plain.color_stream
        assert np.array_equal(sym.colors(ordered), plain.colors(ordered))
        origins, directions = rays(rng, plain, 300)
        t0, v0, c0 = plain.raycast(origins, directions, colors=True)
        t1, v1, c1 = sym.raycast(origins, directions, colors=True)
        assert np.array_equal(v1, v0)
        assert np.array_equal(t1, t0)
        assert np.array_equal(c1, c0)
        assert sym.stats["colors"]["count"] == len(ordered)
        assert_same_answers(plain, sym, rng)


def test_an_ssvdag_file_whose_counts_are_wrong_is_refused() -> None:
    rng = np.random.default_rng(19)
    _, data, _ = colored_pair(rng, 5)
    f = svdag_format.decode(data)
    assert f.counts is not None
    f.counts[1] = f.counts[1] + np.uint64(1)
    with pytest.raises(
        FormatError, match=r"counts: level 1 node 0 holds \d+ voxels, its subtree holds \d+"
    ):
        ssvdag.to_nodes(f)
