"""The SSVDAG encoding (docs/format.md, "The ssvdag encoding"): writer, reader, hostile files."""

from __future__ import annotations

import itertools
import json
import struct
import zlib
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from svdag_opencl.device import get_context

from svdag import FormatError, ssvdag
from svdag import format as svdag_format
from svdag.grid import Grid
from svdag.nodes import DagNodes
from svdag.symmetric import SymmetricDag, SymmetricLevel, canonical_interior, to_plain
from svdag_service.builder import ssvdag_encode, symmetry
from svdag_service.builder.canonical_device import LevelForms
from svdag_service.builder.pipeline import BuildOptions, build_mesh, dag_counts
from svdag_service.builder.reduce import dag_from_voxels
from svdag_service.builder.ssvdag_encode import (
    encode_ssvdag,
    order_for_file,
    symmetric_file,
)
from svdag_service.builder.symmetry import reduce_symmetric

from ..paths import MESHES
from .test_symmetry import assert_minimal_and_groups, assert_same_dag, symmetrized

SHARED = [
    "stanford_bunny.obj",
    "sponza_decimated.obj",
    "fandisk.obj",
    "teapot.obj",
    "suzanne.obj",
    "adis16480.stl",
]


def file_of(dag: DagNodes) -> bytes:
    return encode_ssvdag(
        reduce_symmetric(dag), voxels=dag.voxel_count(), origin=(0.5, -1.0, 2.0), voxel_size=0.125
    )


def header_of(data: bytes) -> dict[str, Any]:
    (hlen,) = struct.unpack("<Q", data[8:16])
    header: dict[str, Any] = json.loads(data[16 : 16 + hlen])
    return header


def halfword_levels(data: bytes) -> tuple[dict[str, Any], list[list[int]]]:
    """The header and each level's halfwords (leaf level too: four per leaf)."""
    header = header_of(data)
    (hlen,) = struct.unpack("<Q", data[8:16])
    words = np.frombuffer(data[16 + hlen :], dtype="<u4")
    levels = []
    for lv in header["levels"]:
        part = words[lv["offset"] : lv["offset"] + lv["words"]]
        levels.append(part.view("<u2").tolist())
    return header, levels


def rebuild(header: dict[str, Any], levels: list[list[int]], **changes: Any) -> bytes:
    """A file of the given halfwords per level (each padded to whole words), with the
    header's level table, payload size and crc made to match; ``changes`` override keys."""
    parts, table, offset = [], [], 0
    for lv, hw in zip(header["levels"], levels, strict=True):
        raw = np.array(hw + [0] * (len(hw) & 1), dtype="<u2").tobytes()
        parts.append(raw)
        table.append({"nodes": lv["nodes"], "offset": offset, "words": len(raw) // 4})
        offset += len(raw) // 4
    payload = b"".join(parts)
    new = dict(header, levels=table, payload_words=offset, payload_crc32=zlib.crc32(payload))
    new.update(changes)
    text = json.dumps(new, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return b"".join((b"SVDAG\r\n\x1a", struct.pack("<Q", len(text)), text, payload))


# ------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize(
    ("depth", "count", "mirrors"),
    [
        (2, 0, []),
        (2, 9, []),
        (3, 0, []),
        (3, 1, []),
        (3, 40, []),
        (4, 300, []),
        (4, 60, [3]),
        (5, 40, [5, 6, 3]),
        (5, 2000, [1]),
        (6, 600, [7]),
        (6, 20000, []),
        (7, 0, []),
    ],
)
def test_random_grids_round_trip(depth: int, count: int, mirrors: list[int]) -> None:
    rng = np.random.default_rng(depth * 7919 + count)
    voxels = symmetrized(rng.integers(0, 1 << depth, (count, 3)), depth, mirrors)
    dag = dag_from_voxels(voxels, depth)
    data = file_of(dag)
    assert_same_dag(ssvdag.decode_ssvdag(data), dag)
    f = svdag_format.decode(data)
    sym = ssvdag.read_symmetric(f)
    assert_minimal_and_groups(sym)  # brute force over dense sub-grids
    assert sym.level_nodes() == reduce_symmetric(dag).level_nodes()
    assert [lv.nodes for lv in f.levels] == sym.level_nodes()


def test_long_pointers_at_every_level_kind() -> None:
    """Levels of more than 8192 nodes below interior and leaf levels: 32-bit pointers to
    halfword offsets and to leaf numbers, beside 16-bit ones."""
    rng = np.random.default_rng(5)
    dag = dag_from_voxels(rng.integers(0, 256, (300000, 3)), 8)
    data = file_of(dag)
    assert_same_dag(ssvdag.decode_ssvdag(data), dag)
    sym = ssvdag.read_symmetric(svdag_format.decode(data))
    assert sym.level_nodes()[-2] > ssvdag.SHORT_NODES
    assert sym.level_nodes()[-1] > ssvdag.SHORT_NODES
    _, levels = halfword_levels(data)
    assert any(h >> 8 for h in levels[-3])  # long flags above an interior level
    assert any(h >> 8 for h in levels[-2])  # and above the leaf level
    grid = Grid(origin=(0.0, 0.0, 0.0), voxel_size=1.0, depth=8)
    counts = dag_counts(dag, voxels=dag.voxel_count(), triangles=None, grid=grid.to_json())
    stats, again = symmetric_file(dag, grid, {"stats": counts})
    assert stats["dag_bytes"] == 4 * header_of(again)["payload_words"]
    assert_same_dag(ssvdag.decode_ssvdag(again), dag)


@pytest.mark.parametrize("name", SHARED)
def test_shared_meshes_at_depth_8(name: str) -> None:
    result = build_mesh(MESHES / name, BuildOptions(depth=8))
    plain_header = header_of(result.data)
    dag = svdag_format.to_nodes(svdag_format.decode(result.data))
    grid = Grid.from_header(plain_header)
    extra = {"builder": plain_header["builder"], "stats": plain_header["stats"]}
    stats, data = symmetric_file(dag, grid, extra)
    assert_same_dag(ssvdag.decode_ssvdag(data), dag)
    header = header_of(data)
    assert header["stats"] == stats
    assert header["grid"] == plain_header["grid"]
    assert header["builder"] == plain_header["builder"]
    assert stats["encoding"] == "ssvdag"
    assert stats["svdag_bytes"] == 4 * sum(dag.level_words())
    assert stats["dag_bytes"] == 4 * header["payload_words"]
    assert stats["symmetry_ratio"] == stats["dag_bytes"] / stats["svdag_bytes"]
    assert stats["svdag_nodes"] == sum(dag.level_nodes())
    assert [lv["dag_nodes"] for lv in stats["levels"]] == [lv["nodes"] for lv in header["levels"]]
    assert stats["dag_bytes"] < 0.7 * stats["svdag_bytes"]


def test_file_is_a_version_2_file_that_a_version_1_reader_refuses() -> None:
    data = file_of(dag_from_voxels(np.array([(1, 2, 3), (5, 6, 7)]), 4))
    header = header_of(data)
    assert (header["version"], header["encoding"], header["sections"]) == (2, "ssvdag", [])
    assert set(header["ssvdag"]) == {"root_mirror"}
    assert svdag_format.decode(data).header == header  # checks 1-17 and the sections
    with pytest.raises(FormatError, match=r"^unsupported version 2 \(this reader knows 1\)$"):
        svdag_format.decode(data, versions=(1,))


# ------------------------------------------------------------------------------- known shapes


def test_eight_corners_store_one_node_a_level() -> None:
    corners = np.array(list(itertools.product((0, 31), repeat=3)))
    data = file_of(dag_from_voxels(corners, 5))
    header, levels = halfword_levels(data)
    assert [lv["nodes"] for lv in header["levels"]] == [1, 1, 1, 1]
    # The root: all 8 children, short pointers to node 0 with mirrors 0..7; below, one
    # child in octant 0; the leaf holds voxel (0, 0, 0).
    assert levels[0] == [255, *[m << 13 for m in range(8)], 0]
    assert levels[1] == [0x0001, 0x0000]
    assert levels[2] == [0x0001, 0x0000]
    assert levels[3] == [1, 0, 0, 0]
    assert header["ssvdag"] == {"root_mirror": 0}


def test_mirror_symmetric_shape_stores_a_known_count() -> None:
    """An L-shaped tromino of leaves in the low octant, mirrored into all 8 octants of a
    16^3 grid: the root, one level-1 node, and one leaf per distinct leaf up to a mirror."""
    leaf_a = [(0, 0, 0), (1, 0, 0)]  # a domino along x
    leaf_b = [(0, 0, 0)]  # a single voxel
    voxels = list(leaf_a) + [(x + 4, y, z) for x, y, z in leaf_b]
    voxels += [(x, y + 4, z) for x, y, z in leaf_b]
    full = symmetrized(np.array(voxels), 4, list(range(1, 8)))
    dag = dag_from_voxels(full, 4)
    data = file_of(dag)
    header = header_of(data)
    assert dag.level_nodes() == [1, 8, 16]
    assert [lv["nodes"] for lv in header["levels"]] == [1, 1, 2]
    assert_same_dag(ssvdag.decode_ssvdag(data), dag)


def test_shape_symmetric_only_along_a_diagonal() -> None:
    """A set mapped onto itself by (x, y) -> (15 - x, 15 - y) only: the root's group is
    {0, 3}, and its two non-empty octants (0 and 3) are one stored node."""
    voxels = np.array([(1, 2, 0), (2, 7, 1), (5, 5, 3), (0, 6, 6)])
    full = symmetrized(voxels, 4, [3])
    dag = dag_from_voxels(full, 4)
    data = file_of(dag)
    sym = ssvdag.read_symmetric(svdag_format.decode(data))
    assert int(sym.groups[0][0]) == 0b1001
    assert dag.level_nodes()[1] == 2
    assert sym.level_nodes()[1] == 1
    assert_minimal_and_groups(sym)
    assert_same_dag(ssvdag.decode_ssvdag(data), dag)


def test_nodes_are_ordered_by_reference_count_and_bytes_do_not_depend_on_numbering() -> None:
    rng = np.random.default_rng(3)
    dag = dag_from_voxels(rng.integers(0, 64, (3000, 3)), 6)
    sym = reduce_symmetric(dag)
    data = encode_ssvdag(sym, voxels=dag.voxel_count(), origin=(0.0, 0.0, 0.0), voxel_size=1.0)
    stored = ssvdag.read_symmetric(svdag_format.decode(data))
    below = stored.level_nodes()[1:]
    for lvl, n in zip(stored.interior, below, strict=True):
        refs = np.bincount(lvl.children, minlength=n)
        assert np.all(refs[1:] <= refs[:-1])
    shuffled = shuffle(sym, rng)
    assert_same_dag(to_plain(shuffled), dag)
    again = encode_ssvdag(
        shuffled, voxels=dag.voxel_count(), origin=(0.0, 0.0, 0.0), voxel_size=1.0
    )
    assert again == data
    assert order_for_file(stored).level_nodes() == stored.level_nodes()


def shuffle(sym: SymmetricDag, rng: np.random.Generator) -> SymmetricDag:
    """The same DAG with every level below the root numbered at random."""
    levels = list(sym.interior)
    groups = list(sym.groups)
    leaves = sym.leaves
    for i in range(len(levels)):
        n = sym.level_nodes()[i + 1]
        order = rng.permutation(n)  # new node r is old node order[r]
        rank = np.empty(n, dtype=np.uint32)
        rank[order] = np.arange(n, dtype=np.uint32)
        lvl = levels[i]
        levels[i] = SymmetricLevel(lvl.masks, rank[lvl.children], lvl.transforms)
        groups[i + 1] = groups[i + 1][order]
        if i + 1 < len(levels):
            nxt = levels[i + 1]
            first = nxt.first_child()
            take = np.concatenate([np.arange(first[o], first[o + 1]) for o in order])
            levels[i + 1] = SymmetricLevel(
                nxt.masks[order], nxt.children[take], nxt.transforms[take]
            )
        else:
            leaves = leaves[order]
    return SymmetricDag(sym.depth, levels, leaves, groups, sym.root_transform)


# ------------------------------------------------------------------------------- hostile files


def two_leaf_file() -> tuple[dict[str, Any], list[list[int]]]:
    """Depth 3: a root with children 0 and 6, two different leaves (no symmetry)."""
    voxels = np.array([(0, 0, 0), (1, 0, 0), (0, 5, 6)])
    return halfword_levels(file_of(dag_from_voxels(voxels, 3)))


def deep_file() -> tuple[dict[str, Any], list[list[int]]]:
    rng = np.random.default_rng(11)
    return halfword_levels(file_of(dag_from_voxels(rng.integers(0, 32, (400, 3)), 5)))


Edit = Callable[[dict[str, Any], list[list[int]]], bytes]


def _set(level: int, index: int, value: int) -> Edit:
    def edit(header: dict[str, Any], levels: list[list[int]]) -> bytes:
        levels[level][index] = value
        return rebuild(header, levels)

    return edit


def _long_leaf_pointer(header: dict[str, Any], levels: list[list[int]]) -> bytes:
    root = levels[0]
    mask = root[0] & 0xFF
    # The first child's pointer made long (value and mirror kept): to leaf 0 or 1.
    low = root[1]
    word = (low >> 13) << 29 | (low & 0x1FFF)
    size = 1 + bin(mask).count("1")
    levels[0] = [mask | (mask & -mask) << 8, word & 0xFFFF, word >> 16, *root[2:size]]
    return rebuild(header, levels)


def _truncated(header: dict[str, Any], levels: list[list[int]]) -> bytes:
    levels[-1] = levels[-1][:-4]
    return rebuild(header, levels)


def _leaf_changed(header: dict[str, Any], levels: list[list[int]]) -> bytes:
    levels[-1][0] ^= 1 << 15  # the same count of leaves, another first leaf
    return rebuild(header, levels)


def _header(**changes: Any) -> Edit:
    def edit(header: dict[str, Any], levels: list[list[int]]) -> bytes:
        return rebuild(header, levels, **changes)

    return edit


HOSTILE_SMALL: list[tuple[str, Edit, str]] = [
    ("short pointer out of range", _set(0, 1, 7), r"level 0: a pointer leaves the leaf level"),
    (
        "flag for an absent child",
        _set(0, 0, 0x0241),
        r"level 0: a long-pointer flag names an absent",
    ),
    (
        "long pointer to a low leaf",
        _long_leaf_pointer,
        r"level 0: a pointer's width does not match",
    ),
    ("truncated leaf level", _truncated, r"leaf level words != 2 x nodes"),
    ("non-zero padding", _set(0, 3, 5), r"level 0: nodes do not tile its halfwords 0\.\.3"),
    ("unreferenced leaf", _set(0, 2, 0), r"level 1: node 1 is not pointed to"),
    ("bad root mirror", _header(ssvdag={"root_mirror": 9}), r"root_mirror 9 is not a mirror"),
    ("no ssvdag object", _header(ssvdag=None), r"header 'ssvdag' must be an object"),
    ("voxel count", _header(voxels=4), r"the DAG holds 3 voxels, the header says 4"),
    ("another leaf", _leaf_changed, r"the DAG holds \d+ voxels|not minimal"),
]


@pytest.mark.parametrize(
    ("what", "edit", "message"), HOSTILE_SMALL, ids=[h[0] for h in HOSTILE_SMALL]
)
def test_hostile_small_files(what: str, edit: Edit, message: str) -> None:
    header, levels = two_leaf_file()
    assert ssvdag.decode_ssvdag(rebuild(header, levels))  # the untouched file reads
    with pytest.raises(FormatError, match=message):
        ssvdag.decode_ssvdag(edit(header, levels))


def test_pointer_into_an_interior_level_out_of_range() -> None:
    header, levels = deep_file()
    n1 = header["levels"][1]["nodes"]
    levels[0][1] = (levels[0][1] & 0xE000) | n1
    with pytest.raises(FormatError, match=r"level 0: a short pointer leaves level 1"):
        ssvdag.decode_ssvdag(rebuild(header, levels))


def test_unnormalized_mirror_is_refused() -> None:
    """A pointer to a child invariant under some mirror g must carry the smallest of
    {t, t ^ g}: the other one is refused (it would be a second form of one pointer)."""
    # One leaf holding the 8 corners of its 4^3 cube, invariant under every mirror: the
    # root's pointer to it takes mirror 0 only.
    full = np.array(list(itertools.product((0, 3), repeat=3)))
    header, levels = halfword_levels(file_of(dag_from_voxels(full, 3)))
    assert levels[0] == [0x0001, 0x0000]
    levels[0][1] = 5 << 13
    with pytest.raises(FormatError, match=r"level 0: a pointer's mirror \[5\] is not the smallest"):
        ssvdag.decode_ssvdag(rebuild(header, levels))
    # The 8 corners of the grid: the root is invariant under every mirror.
    corners = np.array(list(itertools.product((0, 7), repeat=3)))
    header, levels = halfword_levels(file_of(dag_from_voxels(corners, 3)))
    with pytest.raises(FormatError, match=r"root_mirror 3 is not the smallest of its coset"):
        ssvdag.decode_ssvdag(rebuild(header, levels, ssvdag={"root_mirror": 3}))


def test_non_minimal_file_is_refused() -> None:
    """Two stored leaves that are mirrors of each other: read, but not minimal."""
    voxels = np.array([(0, 0, 0), (7, 0, 0)])  # leaf (0,0,0) and its x mirror (3,0,0)
    header, levels = halfword_levels(file_of(dag_from_voxels(voxels, 3)))
    assert [lv["nodes"] for lv in header["levels"]] == [1, 1]
    # The root: children 0 and 1, both to leaf 0 (mirrors 0 and 1); make child 1 point
    # to a second leaf, the mirror of the first, with mirror 0.
    assert levels[0] == [0x0003, 0x0000, 0x2000, 0]
    levels[0][2] = 0x0001
    levels[1] = levels[1] + [0x0008, 0, 0, 0]  # voxel (3, 0, 0)
    header["levels"][1]["nodes"] = 2
    data = rebuild(header, levels)
    with pytest.raises(FormatError, match=r"^the SSVDAG is not minimal"):
        ssvdag.decode_ssvdag(data)
    plain = ssvdag.decode_ssvdag(data, check_minimal=False)
    assert plain.voxel_count() == 2


def test_hostile_interior_levels() -> None:
    header, levels = deep_file()
    assert ssvdag.decode_ssvdag(rebuild(header, levels))
    # a long pointer in a level whose next level has few nodes
    bad = [list(hw) for hw in levels]
    mask = bad[0][0]
    size = 1 + bin(mask).count("1")
    bad[0] = [mask | (mask & -mask) << 8, bad[0][1], 0, *bad[0][2:size]]
    with pytest.raises(FormatError, match=r"level 0: a long pointer, but level 1 has"):
        ssvdag.decode_ssvdag(rebuild(header, bad))
    # one halfword too many at the end of level 1
    bad = [list(hw) for hw in levels]
    bad[1] = bad[1] + [0x0001, 0x0000]
    with pytest.raises(FormatError, match=r"level 1: nodes do not tile"):
        ssvdag.decode_ssvdag(rebuild(header, bad))
    # one node fewer than the pointers reach
    changed = json.loads(json.dumps(header))
    changed["levels"][2]["nodes"] -= 1
    with pytest.raises(FormatError, match=r"level 1: a short pointer leaves level 2"):
        ssvdag.decode_ssvdag(rebuild(changed, levels))
    # a header that is not an SSVDAG header
    with pytest.raises(FormatError, match=r"header 'encoding' is not 'ssvdag'"):
        ssvdag.decode_ssvdag(rebuild(header, levels, encoding="svdag"))


def test_long_pointer_landing_among_the_first_nodes() -> None:
    """Above a level of more than 8192 nodes, a long pointer whose offset lies among the
    first 8192 nodes (a short pointer's place) or off the level is refused."""
    rng = np.random.default_rng(5)
    header, levels = halfword_levels(file_of(dag_from_voxels(rng.integers(0, 256, (300000, 3)), 8)))
    li = len(levels) - 3  # points into the last interior level, of > 8192 nodes
    hw = levels[li]
    # The first node with a long flag: its first long pointer's offset is rewritten.
    pos, found = 0, None
    while pos < len(hw) - 1:
        h = hw[pos]
        mask, flags = h & 0xFF, h >> 8
        if flags:
            c = (flags & -flags).bit_length() - 1
            before = bin(mask & ((1 << c) - 1)).count("1")
            found = pos + 1 + before
            break
        pos += 1 + bin(mask).count("1") + bin(flags).count("1")
    assert found is not None
    mirror = hw[found + 1] >> 13
    for offset, message in [
        (2, r"lands among the first 8192 nodes"),
        (len(levels[li + 1]) + 10, r"a long pointer leaves level"),
    ]:
        bad = [list(x) for x in levels]
        word = mirror << 29 | offset
        bad[li][found], bad[li][found + 1] = word & 0xFFFF, word >> 16
        with pytest.raises(FormatError, match=message):
            ssvdag.decode_ssvdag(rebuild(header, bad))


def test_short_starts_are_the_first_nodes() -> None:
    rng = np.random.default_rng(5)
    data = file_of(dag_from_voxels(rng.integers(0, 256, (300000, 3)), 8))
    f = svdag_format.decode(data)
    li = len(f.levels) - 2
    starts = ssvdag.short_starts(f, li)
    assert starts.shape[0] == min(8192, f.levels[li].nodes)
    hw = np.frombuffer(data, dtype="<u2", offset=len(data) - 4 * f.header["payload_words"])
    hw = hw[2 * f.levels[li].offset :]
    sizes = [1 + bin(h & 0xFF).count("1") + bin(h >> 8).count("1") for h in hw[starts[:50]]]
    assert np.array_equal(starts[1:50], np.cumsum(sizes)[:49])


def test_threaded_slices_give_the_same_file(monkeypatch: pytest.MonkeyPatch) -> None:
    """Small slices (many of them, canonicalized and laid out in threads) give the same
    reduction and the same bytes as one slice a level."""
    rng = np.random.default_rng(8)
    dag = dag_from_voxels(rng.integers(0, 128, (60000, 3)), 7)
    whole = file_of(dag)
    monkeypatch.setattr(symmetry, "_SLICE", 1000)
    monkeypatch.setattr(ssvdag_encode, "_SLICE", 700)
    assert file_of(dag) == whole
    assert_same_dag(ssvdag.decode_ssvdag(whole), dag)


def test_device_canonical_forms_match_the_numpy_reference() -> None:
    """canonical.cl against symmetric.canonical_interior on random nodes: every mask (0,
    an empty root's, too), random children, mirrors and groups below (any set holding
    mirror 0), so that every candidate count, tie and coset occurs."""
    rng = np.random.default_rng(12)
    masks = np.concatenate([np.arange(256), rng.integers(1, 256, 30000)]).astype(np.uint8)
    total = int(np.unpackbits(masks).sum())
    children = rng.integers(0, 40, total).astype(np.uint32)  # (few ids: many equal slots)
    transforms = rng.integers(0, 8, total).astype(np.uint8)
    groups_below = (rng.integers(0, 256, 40) | 1).astype(np.uint8)
    groups_below[:4] = (1, 3, 0x0F, 0xFF)
    want = canonical_interior(masks, children, transforms, groups_below)
    got = LevelForms(get_context(), groups_below)(masks, children, transforms)
    np.testing.assert_array_equal(got.keys, want.keys)
    np.testing.assert_array_equal(got.mirrors, want.mirrors)
    np.testing.assert_array_equal(got.groups, want.groups)


def test_the_device_gives_the_same_reduction(monkeypatch: pytest.MonkeyPatch) -> None:
    """The reduction on the OpenCL device (symmetric_file's: canonical.cl's forms, the
    device's key tables) and the numpy reference give the same stored nodes, numbers,
    mirrors and groups, in slices too."""
    rng = np.random.default_rng(9)
    dag = dag_from_voxels(rng.integers(0, 128, (60000, 3)), 7)
    monkeypatch.setattr(symmetry, "_SLICE", 900)
    a, b = reduce_symmetric(dag), reduce_symmetric(dag, get_context())
    assert a.root_transform == b.root_transform
    np.testing.assert_array_equal(a.leaves, b.leaves)
    for x, y in zip(a.groups, b.groups, strict=True):
        np.testing.assert_array_equal(x, y)
    for p, q in zip(a.interior, b.interior, strict=True):
        for field in ("masks", "children", "transforms"):
            np.testing.assert_array_equal(getattr(p, field), getattr(q, field))


def test_threaded_keeps_the_order_and_a_bounded_window() -> None:
    running: list[int] = []

    def work(i: int) -> int:
        running.append(i)
        return i * i

    items = iter(range(100))
    out = []
    for value in symmetry.threaded(work, items, workers=2):
        out.append(value)
        assert len(running) <= len(out) + 4  # at most 2 x workers pending
    assert out == [i * i for i in range(100)]


def test_plain_readers_refuse_an_ssvdag_file_and_the_dag_decodes_it(tmp_path: Any) -> None:
    """format.to_nodes reads the plain layout only: an SSVDAG payload read as plain words
    would be nonsense, so it refuses it; DAG and DAG.load decode it (through
    ssvdag.to_nodes) and answer as the plain DAG."""
    from svdag import DAG

    rng = np.random.default_rng(3)
    voxels = np.unique(rng.integers(0, 32, size=(400, 3)), axis=0)
    plain = dag_from_voxels(voxels, 5)
    data = file_of(plain)
    path = tmp_path / "s.svdag"
    path.write_bytes(data)
    with pytest.raises(FormatError, match="'encoding' 'ssvdag' is not the plain layout"):
        svdag_format.to_nodes(svdag_format.decode(data))
    assert ssvdag.decode_ssvdag(data).voxel_count() == len(voxels)
    for dag in (DAG(data), DAG.load(path)):
        assert dag.voxel_count() == len(voxels)
        assert_same_dag(dag.nodes, plain)
