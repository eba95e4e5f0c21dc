"""DAG.load of a path (memory-mapped, queries on the words) against the in-memory path.

The reference answers come from the nodes as arrays (``DagNodes``: the pre-mapping
reader's descent, its leaf walk and ``voxel_order.depth_first_index``) and from dense
grids; the mapped DAG must give the same ones for contains, raycast (numpy and compiled
walks), to_dense(box), iter_voxels, voxel_count(box) and colours, and hostile files must
still fail with docs/format.md's messages.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from svdag import DAG, FormatError, _fast, _rays, colors
from svdag import format as fmt
from svdag.nodes import DagNodes, popcount8
from svdag.voxel_order import depth_first_index, depth_first_key
from svdag_service.builder.pipeline import BuildOptions, build_mesh
from svdag_service.builder.reduce import dag_from_voxels
from tests.client.client_helpers import random_grid
from tests.paths import MESHES


def node_locate(nodes: DagNodes, v: NDArray[np.int64]) -> NDArray[np.int64]:
    """The in-memory reader's descent on node indices (-1 set, else the empty cube's log2)."""
    depth = nodes.depth
    out = np.full(v.shape[0], -1, dtype=np.int64)
    idx = np.arange(v.shape[0])
    node = np.zeros(v.shape[0], dtype=np.int64)
    for li, lvl in enumerate(nodes.interior):
        shift = depth - 1 - li
        b = (v[idx] >> shift) & 1
        octant = b[:, 0] | (b[:, 1] << 1) | (b[:, 2] << 2)
        mask = lvl.masks[node].astype(np.int64)
        has = ((mask >> octant) & 1).astype(bool)
        out[idx[~has]] = shift
        idx, node, mask, octant = idx[has], node[has], mask[has], octant[has]
        rank = popcount8(mask & ((1 << octant) - 1)).astype(np.int64)
        node = lvl.children[lvl.first_child()[node] + rank].astype(np.int64)
    leaf = nodes.leaves[node]
    local = v[idx] & 3
    bit = (local[:, 0] + 4 * local[:, 1] + 16 * local[:, 2]).astype(np.uint64)
    is_set = ((leaf >> bit) & np.uint64(1)).astype(bool)
    sub = (local[:, 0] >> 1) | ((local[:, 1] >> 1) << 1) | ((local[:, 2] >> 1) << 2)
    from svdag._words import SUBBLOCK

    out[idx] = np.where(is_set, -1, np.where((leaf & SUBBLOCK[sub]) == 0, 1, 0))
    return out


def mapped(tmp_path: Path, data: bytes, name: str = "a.svdag") -> DAG:
    path = tmp_path / name
    path.write_bytes(data)
    return DAG.load(path)


def paint(voxels: NDArray[np.int64]) -> NDArray[np.uint8]:
    v = voxels.astype(np.int64)
    rgb = np.stack([7 * v[:, 0] + v[:, 2], 255 - 5 * v[:, 1], 3 * (v[:, 0] + v[:, 2])])
    out: NDArray[np.uint8] = (rgb.T % 256).astype(np.uint8)
    return out


def colored_bytes(voxels: NDArray[np.int64], depth: int) -> bytes:
    ordered = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
    nodes = dag_from_voxels(voxels, depth)
    return fmt.encode(
        nodes,
        voxels=nodes.voxel_count(),
        origin=(0.5, -2.0, 1.0),
        voxel_size=0.25,
        colors=colors.encode(paint(ordered), 0),
    )


CASES = {
    "random6": lambda: DAG.from_nodes(
        dag_from_voxels(np.argwhere(random_grid(np.random.default_rng(3), 6, 0.3)), 6),
        origin=(-1.0, 2.0, 0.5),
        voxel_size=0.125,
    ).to_bytes(),
    "random8": lambda: DAG.from_nodes(
        dag_from_voxels(np.argwhere(random_grid(np.random.default_rng(4), 8, 0.05)), 8)
    ).to_bytes(),
    "bunny9": lambda: build_mesh(MESHES / "stanford_bunny.obj", BuildOptions(depth=9)).data,
    "teapot8": lambda: build_mesh(MESHES / "teapot.obj", BuildOptions(depth=8)).data,
}


@pytest.fixture(scope="module", params=sorted(CASES))
def pair(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> tuple[DAG, DAG]:
    """(in memory, mapped) DAGs of one file."""
    make: Callable[[], bytes] = CASES[request.param]
    data = make()
    return DAG(data), mapped(tmp_path_factory.mktemp("m"), data)


def test_the_mapped_file_is_the_same_file(pair: tuple[DAG, DAG], tmp_path: Path) -> None:
    memory, disk = pair
    assert disk.to_bytes() == memory.to_bytes()
    assert (disk.depth, disk.voxels, disk.levels, disk.header) == (
        memory.depth,
        memory.voxels,
        memory.levels,
        memory.header,
    )
    assert disk.nbytes == memory.nbytes
    disk.save(tmp_path / "copy.svdag")
    assert (tmp_path / "copy.svdag").read_bytes() == memory.to_bytes()
    assert disk.stats == memory.stats  # builds the nodes on first use
    assert disk.validate() is disk


def test_contains_and_locate(pair: tuple[DAG, DAG]) -> None:
    memory, disk = pair
    rng = np.random.default_rng(1)
    n = disk.resolution
    v = rng.integers(0, n, (50000, 3))
    set_voxels = np.concatenate(list(memory.iter_voxels()))[:5000]
    v = np.concatenate([v, set_voxels])
    assert np.array_equal(disk._locate(v), node_locate(memory.nodes, v))
    points = disk.grid.to_mesh(v + rng.random(v.shape))
    points = np.concatenate([points, disk.grid.to_mesh(rng.random((1000, 3)) * (n + 8) - 4)])
    assert np.array_equal(disk.contains(points), memory.contains(points))
    assert disk.contains(points[:5000]).sum() > 0


def rays(dag: DAG, m: int, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rays from around the grid towards points inside it, some axis-aligned."""
    rng = np.random.default_rng(seed)
    n, g = dag.resolution, dag.grid
    centre = np.asarray(g.origin) + g.voxel_size * n / 2
    out = rng.normal(size=(m, 3))
    out /= np.linalg.norm(out, axis=1)[:, None]
    origins = centre + out * g.voxel_size * n
    targets = np.asarray(g.origin) + g.voxel_size * n * rng.random((m, 3))
    directions = targets - origins
    directions[: m // 10, 1:] = 0.0  # along x only
    inside = np.asarray(g.origin) + g.voxel_size * n * rng.random((m // 10, 3))
    origins[-(m // 10) :] = inside  # rays starting in the grid
    return origins, directions


def test_raycast_numpy_compiled_and_the_node_walk(pair: tuple[DAG, DAG]) -> None:
    memory, disk = pair
    o, d = rays(disk, 3000, 2)
    e = _rays.entries(memory.grid, memory.resolution, o, d, np.inf)
    want = _rays.cast(lambda v: node_locate(memory.nodes, v), memory.resolution, e, np.inf)
    for walk in (False, True) if _fast.available() else (False,):
        t, v = disk._raycast(o, d, np.inf, compiled=walk)
        assert np.array_equal(t, want[0]), walk
        assert np.array_equal(v, want[1]), walk
    t, v = disk.raycast(o, d, t_max=float(disk.resolution))
    t2, v2 = memory.raycast(o, d, t_max=float(disk.resolution))
    assert np.array_equal(t, t2)
    assert np.array_equal(v, v2)
    assert np.isfinite(t).sum() > 0


def test_to_dense_boxes(pair: tuple[DAG, DAG]) -> None:
    memory, disk = pair
    n = disk.resolution
    if n <= 512:
        assert np.array_equal(disk.to_dense(), memory.to_dense())
    rng = np.random.default_rng(5)
    for _ in range(6):
        lo = rng.integers(0, n, 3)
        hi = np.minimum(lo + rng.integers(0, 70, 3), n)
        box = np.array([lo, hi])
        got = disk.to_dense(box=box)
        assert got.shape == tuple(hi - lo)
        inside = np.argwhere(np.ones(tuple(hi - lo), dtype=bool)) + lo
        want = (node_locate(memory.nodes, inside) < 0).reshape(got.shape)
        assert np.array_equal(got, want)
        assert disk.voxel_count(box) == int(got.sum())
    total = memory.nodes.voxel_count()
    assert disk.voxel_count([[0, 0, 0], [n, n, n]]) == disk.voxels == total
    lower = [[0, 0, 0], [n, n, n // 2 + 1]]
    upper = [[0, 0, n // 2 + 1], [n, n, n]]
    assert disk.voxel_count(lower) + disk.voxel_count(upper) == total


def test_iter_voxels_chunks(pair: tuple[DAG, DAG]) -> None:
    memory, disk = pair
    got = list(disk.iter_voxels(chunk_size=4096))
    assert all(len(c) <= 4096 for c in got)
    voxels = np.concatenate(got)
    assert len(voxels) == memory.nodes.voxel_count() == disk.voxels
    assert np.all(node_locate(memory.nodes, voxels) < 0)
    assert len(np.unique(voxels, axis=0)) == len(voxels)


def test_box_arguments() -> None:
    grid = np.zeros((8, 8, 8), dtype=bool)
    grid[1, 2, 3] = grid[7, 7, 7] = True
    dag = DAG.from_nodes(dag_from_voxels(np.argwhere(grid), 3))
    assert dag.to_dense([[1, 2, 3], [2, 3, 4]]).tolist() == [[[True]]]
    assert dag.to_dense([[0, 0, 0], [0, 8, 8]]).shape == (0, 8, 8)
    assert dag.voxel_count([[7, 7, 7], [8, 8, 8]]) == 1
    assert dag.voxel_count([[2, 0, 0], [2, 8, 8]]) == 0
    bad: list[object] = [[[0, 0, 0], [9, 8, 8]], [[3, 0, 0], [2, 8, 8]], [[0.5, 0, 0], [1, 1, 1]]]
    for box in [*bad, [1, 2]]:
        with pytest.raises(ValueError, match="box"):
            dag.to_dense(np.asarray(box))


def test_large_box_refused() -> None:
    ijk = np.array([[0, 0, 0], [1023, 5, 700]])
    dag = DAG.from_nodes(dag_from_voxels(ijk, 10))
    with pytest.raises(ValueError, match="too large"):
        dag.to_dense([[0, 0, 0], [1024, 1024, 200]])
    assert dag.to_dense([[1000, 0, 690], [1024, 10, 710]]).sum() == 1
    assert dag.voxel_count([[0, 0, 0], [1024, 1024, 701]]) == 2


def test_colours_on_the_mapped_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    voxels = np.argwhere(random_grid(rng, 7, 0.005))
    data = colored_bytes(voxels, 7)
    memory, disk = DAG(data), mapped(tmp_path, data)
    assert disk.has_colors
    assert disk.version == 2
    sample = voxels[rng.permutation(len(voxels))[:3000]]
    assert np.array_equal(disk.colors(sample), paint(sample))
    assert np.array_equal(disk.colors(sample), memory.colors(sample))
    want = depth_first_index(memory.nodes, sample)
    counts = memory._file.counts
    assert counts is not None
    from svdag._words import color_index

    got = color_index(disk._src, disk._lay, disk._starts, disk._file.counts[:-1], sample)  # type: ignore[index]
    assert np.array_equal(got, want)
    o, d = rays(disk, 500, 3)
    _t, v, c = disk.raycast(o, d, colors=True)
    hit = v[:, 0] >= 0
    assert hit.any()
    assert np.array_equal(c[hit], paint(v[hit]))
    unset = np.argwhere(~random_grid(rng, 7, 0.0))[:1]
    with pytest.raises(ValueError, match="not set"):
        disk.colors(unset)


# ----------------------------------------------------------------------------- hostile


def _header_and_payload(data: bytes) -> tuple[dict[str, object], bytes]:
    (hlen,) = struct.unpack("<Q", data[8:16])
    return json.loads(data[16 : 16 + hlen]), data[16 + hlen :]


def _with_words(data: bytes, edit: Callable[[NDArray[np.uint32]], None]) -> bytes:
    """The file with its payload words edited and its CRC fixed."""
    header, payload = _header_and_payload(data)
    words = np.frombuffer(payload, dtype="<u4").copy()
    edit(words)
    body = words.astype("<u4").tobytes()
    import zlib

    header["payload_crc32"] = zlib.crc32(body)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return data[:8] + struct.pack("<Q", len(text)) + text + body


def _level(data: bytes, li: int) -> tuple[int, int]:
    header, _ = _header_and_payload(data)
    lv = header["levels"][li]  # type: ignore[index]
    return int(lv["offset"]), int(lv["words"])


@pytest.fixture(scope="module")
def plain() -> bytes:
    return DAG.from_nodes(
        dag_from_voxels(np.argwhere(random_grid(np.random.default_rng(9), 6, 0.3)), 6)
    ).to_bytes()


def _last_pointer(w: NDArray[np.uint32], data: bytes, value: int) -> None:
    off, size = _level(data, 2)
    w[off + size - 1] = value


def _one_more_child(w: NDArray[np.uint32], data: bytes) -> None:
    """The middle node of level 3 claims a child more than it has: it runs into the next."""
    off, size = _level(data, 3)
    at = off + size // 2
    while w[at] >> 8 or w[at] == 0xFF:  # a pointer (or a full mask): the next word
        at += 1
    mask = int(w[at])
    w[at] = mask | (~mask & (mask + 1) & 0xFF)


HOSTILE: list[tuple[str, Callable[[bytes], bytes], str]] = [
    (
        "tiling",
        lambda b: _with_words(b, lambda w: _one_more_child(w, b)),
        "level 3: nodes do not tile",
    ),
    ("magic", lambda b: b"XVDAG" + b[5:], "bad magic"),
    ("short", lambda b: b[:10], "shorter than the 16-byte preamble"),
    ("cut", lambda b: b[:-4], "payload is"),
    ("long", lambda b: b + b"\0\0\0\0", "payload is"),
    ("crc", lambda b: b[:-1] + bytes([b[-1] ^ 0x40]), "crc32"),
    ("mask bits", lambda b: _with_words(b, lambda w: w.__setitem__(0, w[0] | 0x100)), "bits 8-31"),
    (
        "pointer out",
        lambda b: _with_words(b, lambda w: _last_pointer(w, b, 1 << 30)),
        "level 2: a child pointer leaves level 3",
    ),
    (
        "pointer inside",
        lambda b: _with_words(b, lambda w: _last_pointer(w, b, _level(b, 3)[0] + 1)),
        "level 3",
    ),
    (
        "empty leaf",
        lambda b: _with_words(b, lambda w: w.__setitem__(slice(-2, None), 0)),
        "a leaf below the root is empty",
    ),
]


@pytest.fixture(params=["one-thread", "split"])
def scan_parts(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The compiled scan of each level in one part, or cut at (nearly) every node (parts
    on several threads, the tiling carried across the cuts)."""
    if request.param == "split":
        if not _fast.available():
            pytest.skip("the compiled reader is not installed")
        monkeypatch.setattr(_fast, "PART_WORDS", 8)
        monkeypatch.setattr(_fast, "PARTS", 64)
    return str(request.param)


@pytest.mark.usefixtures("scan_parts")
def test_a_split_scan_reads_the_same_dag(plain: bytes, tmp_path: Path) -> None:
    dag = mapped(tmp_path, plain)
    assert dag.to_bytes() == plain
    np.testing.assert_array_equal(dag.to_dense(), DAG(plain).to_dense())


@pytest.mark.usefixtures("scan_parts")
@pytest.mark.parametrize(("name", "mutate", "message"), HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_files_fail_the_same_way(
    plain: bytes, tmp_path: Path, name: str, mutate: Callable[[bytes], bytes], message: str
) -> None:
    bad = mutate(plain)
    with pytest.raises(FormatError, match=message) as in_memory:
        DAG(bad)
    with pytest.raises(FormatError, match=message) as on_disk:
        mapped(tmp_path, bad)
    assert str(on_disk.value) == str(in_memory.value), name


def test_deferred_checks_run_on_validate(tmp_path: Path) -> None:
    leaves = np.array([5, 5], dtype=np.uint64)  # two equal leaves under one root
    nodes = fmt.DagNodes(
        depth=3,
        interior=[
            fmt.InteriorLevel(masks=np.array([3], np.uint8), children=np.array([0, 1], np.uint32))
        ],
        leaves=leaves,
    )
    nonminimal = fmt.encode(nodes, voxels=4, origin=(0, 0, 0), voxel_size=1.0)
    with pytest.raises(FormatError, match="not minimal"):
        DAG(nonminimal)
    dag = mapped(tmp_path, nonminimal)  # minimality waits for validate()
    assert dag.contains(np.array([[0.5, 0.5, 0.5]])).tolist() == [True]
    with pytest.raises(FormatError, match="not minimal"):
        dag.validate()
    with pytest.raises(FormatError, match="not minimal"):
        DAG.load(tmp_path / "a.svdag", validate=True)
    lying = fmt.encode(
        dag_from_voxels(np.array([[0, 0, 0]]), 3), voxels=2, origin=(0, 0, 0), voxel_size=1.0
    )
    with pytest.raises(FormatError, match="the DAG holds 1 voxels, the header says 2"):
        mapped(tmp_path, lying, "b.svdag").validate()


def test_empty_and_tiny_files(tmp_path: Path) -> None:
    (tmp_path / "empty.svdag").write_bytes(b"")
    with pytest.raises(FormatError, match="file is 0 bytes"):
        DAG.load(tmp_path / "empty.svdag")
    for depth in (2, 3, 5):
        n = 1 << depth
        for grid in (
            np.zeros((n, n, n), bool),
            random_grid(np.random.default_rng(depth), depth, 0.5),
        ):
            data = DAG.from_nodes(dag_from_voxels(np.argwhere(grid), depth)).to_bytes()
            dag = mapped(tmp_path, data, f"d{depth}.svdag")
            assert np.array_equal(dag.to_dense(), grid)
            assert dag.voxel_count([[0, 0, 0], [n, n, n]]) == int(grid.sum())
            v = np.argwhere(np.ones_like(grid))
            assert np.array_equal(dag._locate(v) < 0, grid.reshape(-1))


@pytest.mark.skipif(not _fast.available(), reason="the compiled reader is not installed")
def test_a_node_running_past_a_cut_fails_the_tiling(monkeypatch: pytest.MonkeyPatch) -> None:
    """Level of two nodes (words 0-2 and 3-4) scanned in two parts cut at word 3: a first
    node claiming a third child runs into the second part."""
    monkeypatch.setattr(_fast, "PART_WORDS", 1)
    monkeypatch.setattr(_fast, "PARTS", 2)
    bits = np.packbits(np.array([1, 0, 0, 1, 0], bool), bitorder="little")
    assert _fast._cuts(bits, 5, 2) == [0, 3, 5]
    for first_mask, failed in ((0b011, 0), (0b111, _fast.TILING)):
        words = np.array([first_mask, 10, 11, 0b1, 10], dtype=np.uint32)
        pointed = np.zeros(2, dtype=np.uint8)
        flags, end, _ = _fast.scan_level(words, 0, 5, bits, 10, 2, pointed, 1)
        assert (flags & _fast.TILING, end) == (failed, 5)
