"""The .svdag writer and reader against FORMAT.md."""

from __future__ import annotations

import json
import struct
import zlib
from typing import Any

import numpy as np
import pytest

from svdag import DAG, FormatError
from svdag import format as svdag_format
from svdag import nodes as svdag_nodes
from svdag_service.builder.reduce import dag_from_voxels


def sample(depth: int = 5) -> tuple[bytes, np.ndarray]:
    rng = np.random.default_rng(depth)
    voxels = np.unique(rng.integers(0, 1 << depth, (200, 3)), axis=0)
    dag = dag_from_voxels(voxels, depth)
    data = svdag_format.encode(
        dag, voxels=len(voxels), origin=(1.0, -2.0, 0.5), voxel_size=0.25, extra={"k": 1}
    )
    return data, voxels


def test_layout_follows_format_md() -> None:
    data, voxels = sample()
    assert data[:8] == b"SVDAG\r\n\x1a"
    (hlen,) = struct.unpack("<Q", data[8:16])
    assert hlen % 8 == 0
    header = json.loads(data[16 : 16 + hlen])
    assert header["format"] == "svdag"
    assert header["version"] == 1
    assert header["leaf"] == "4x4x4"
    assert header["depth"] == 5
    assert len(header["levels"]) == 4
    payload = data[16 + hlen :]
    assert len(payload) == 4 * header["payload_words"]
    assert zlib.crc32(payload) == header["payload_crc32"]
    assert header["voxels"] == len(voxels)
    assert header["grid"] == {"origin": [1.0, -2.0, 0.5], "voxel_size": 0.25}
    offset = 0
    for level in header["levels"]:
        assert level["offset"] == offset
        offset += level["words"]
    assert offset == header["payload_words"]


def test_payload_walk_finds_every_voxel() -> None:
    """Walk the payload words by hand, as a reader without the project's code would."""
    data, voxels = sample(5)
    (hlen,) = struct.unpack("<Q", data[8:16])
    words = np.frombuffer(data[16 + hlen :], dtype="<u4")
    depth = 5
    found: list[tuple[int, int, int]] = []

    def walk(p: int, level: int, x: int, y: int, z: int) -> None:
        if level == depth - 2:
            mask = int(words[p]) | int(words[p + 1]) << 32
            found.extend(
                (4 * x + (bit & 3), 4 * y + (bit >> 2 & 3), 4 * z + (bit >> 4))
                for bit in range(64)
                if mask >> bit & 1
            )
            return
        m = int(words[p])
        assert m >> 8 == 0
        assert m != 0
        slot = p + 1
        for c in range(8):
            if m >> c & 1:
                walk(
                    int(words[slot]),
                    level + 1,
                    2 * x + (c & 1),
                    2 * y + (c >> 1 & 1),
                    2 * z + (c >> 2),
                )
                slot += 1

    walk(0, 0, 0, 0, 0)
    assert sorted(found) == sorted(map(tuple, voxels.tolist()))


def test_round_trip() -> None:
    data, voxels = sample(6)
    f = svdag_format.decode(data)
    dag = svdag_format.to_nodes(f)
    again = svdag_format.encode(
        dag, voxels=len(voxels), origin=(1.0, -2.0, 0.5), voxel_size=0.25, extra={"k": 1}
    )
    assert again == data
    assert svdag_format.is_minimal(dag)


def corrupt_cases(data: bytes) -> list[bytes]:
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16 : 16 + hlen])
    payload = data[16 + hlen :]

    def with_header(h: dict[str, Any], body: bytes = payload) -> bytes:
        text = json.dumps(h).encode()
        text += b" " * (-len(text) % 8)
        return data[:8] + struct.pack("<Q", len(text)) + text + body

    bad_ptr = bytearray(payload)
    bad_ptr[4:8] = struct.pack("<I", 10**6)
    fixed_crc = dict(header, payload_crc32=zlib.crc32(bytes(bad_ptr)))
    return [
        b"",
        data[:10],
        b"NOTADAG!" + data[8:],
        data[:-4],
        data + b"\0\0\0\0",
        data[:-1] + bytes([data[-1] ^ 1]),
        with_header(dict(header, version=2)),
        with_header(dict(header, depth=1)),
        with_header(dict(header, payload_words=header["payload_words"] + 1)),
        with_header({k: v for k, v in header.items() if k != "levels"}),
        with_header(fixed_crc, bytes(bad_ptr)),
        with_header(dict(header, grid={"origin": [2.0**52, 0.0, 0.0], "voxel_size": 1.0})),
        with_header(dict(header, grid={"origin": [0.0, 0.0, 0.0], "voxel_size": 1e308})),
        data[:8] + struct.pack("<Q", 7) + data[16:],
    ]


def test_malformed_files_raise_format_error() -> None:
    data, _ = sample()
    for case in corrupt_cases(data):
        with pytest.raises(FormatError):
            svdag_format.to_nodes(svdag_format.decode(case))


def raw_file(depth: int, levels: list[tuple[int, list[int]]], voxels: int) -> bytes:
    """A .svdag file of hand-laid payload words: per level, root first, (nodes, words)."""
    payload = np.array([w for _, words in levels for w in words], dtype="<u4").tobytes()
    offsets = np.cumsum([0] + [len(words) for _, words in levels]).tolist()
    header = {
        "format": "svdag",
        "version": 1,
        "depth": depth,
        "leaf": "4x4x4",
        "levels": [
            {"nodes": n, "offset": offsets[i], "words": len(words)}
            for i, (n, words) in enumerate(levels)
        ],
        "payload_words": offsets[-1],
        "payload_crc32": zlib.crc32(payload),
        "voxels": voxels,
        "grid": {"origin": [0.0, 0.0, 0.0], "voxel_size": 1.0},
    }
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return svdag_format.MAGIC + struct.pack("<Q", len(text)) + text + payload


def test_a_level_starts_with_a_node() -> None:
    """A word before a level's first node, that no pointer reaches, is not a node: the
    reader must not take it for a child pointer of the level (here it even holds a valid
    leaf address, so every pointer check passes)."""
    # depth 4: root -> one level-1 node -> one leaf (voxel 0); words 0-1, 2-3, 4-5.
    good = raw_file(4, [(1, [0b1, 2]), (1, [0b1, 4]), (1, [1, 0])], voxels=1)
    assert DAG.load(good).voxels == 1
    # The same with a stray word at the start of level 1, pointing at the leaf (word 5).
    stray = raw_file(4, [(1, [0b1, 3]), (1, [5, 0b1, 5]), (1, [1, 0])], voxels=1)
    with pytest.raises(FormatError, match="level 1"):
        svdag_format.to_nodes(svdag_format.decode(stray))
    with pytest.raises(FormatError):
        DAG.load(stray)
    # Two level-1 nodes (the check of minimality then compares them): still a FormatError.
    leaves = [1, 0, 2, 0]
    two = raw_file(4, [(1, [0b11, 3, 5]), (2, [0b1, 7, 0b1, 9]), (2, leaves)], voxels=2)
    assert DAG.load(two).voxels == 2
    stray_two = raw_file(4, [(1, [0b11, 4, 6]), (2, [8, 0b1, 8, 0b1, 10]), (2, leaves)], voxels=2)
    with pytest.raises(FormatError, match="level 1"):
        DAG.load(stray_two)


def test_grid_must_be_resolvable_in_float64() -> None:
    # A mesh at 1e5 with a unit extent at depth 17 is fine; voxels of one float64 step are not.
    assert svdag_format.grid_problem((1e5, 1e5, -1e5), 1 / 2**17, 17) is None
    assert svdag_format.grid_problem((0.0, 0.0, 0.0), 1e-300, 17) is None
    problem = svdag_format.grid_problem((2.0**52, 0.0, 0.0), 1.0, 2)
    assert problem is not None
    assert "voxel_size" in problem
    dag = dag_from_voxels(np.zeros((1, 3), np.int64), 2)
    with pytest.raises(ValueError, match="too small"):
        svdag_format.encode(dag, voxels=1, origin=(1e17, 0.0, 0.0), voxel_size=1.0)


@pytest.mark.parametrize("depth", [3, 5, 7])
def test_payload_and_counts_do_not_depend_on_slices(
    monkeypatch: pytest.MonkeyPatch, depth: int
) -> None:
    rng = np.random.default_rng(depth)
    voxels = np.unique(rng.integers(0, 1 << depth, (3000, 3)), axis=0)
    whole, _ = svdag_format.to_payload(dag_from_voxels(voxels, depth))
    svo = dag_from_voxels(voxels, depth).svo_level_nodes()
    for step in (1, 3, 7):
        monkeypatch.setattr(svdag_format, "_PAYLOAD_SLICE", step)
        monkeypatch.setattr(svdag_nodes, "_SPREAD_SLICE", step)
        dag = dag_from_voxels(voxels, depth)
        sliced, _ = svdag_format.to_payload(dag)
        assert np.array_equal(sliced, whole)
        assert dag.voxel_count() == len(voxels)
        assert dag.svo_level_nodes() == svo


def _two_nodes(
    children_a: list[int], children_b: list[int], mask: int = 0b11
) -> svdag_format.DagNodes:
    level = svdag_format.InteriorLevel(
        masks=np.array([mask, mask], dtype=np.uint8),
        children=np.array(children_a + children_b, dtype=np.uint32),
    )
    leaves = np.array([1, 2, 3], dtype=np.uint64)
    return svdag_format.DagNodes(depth=4, interior=[level, level], leaves=leaves)


def test_is_minimal_compares_whole_nodes(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(9)
    dag = dag_from_voxels(rng.integers(0, 64, (2000, 3)), 6)
    assert svdag_format.is_minimal(dag)
    equal = _two_nodes([0, 1], [0, 1])
    swapped = _two_nodes([0, 1], [1, 0])  # same children, other order: different nodes
    assert not svdag_format.is_minimal(equal)
    assert svdag_format.is_minimal(swapped)
    twin_leaves = svdag_format.DagNodes(
        depth=4, interior=dag.interior[:2], leaves=np.array([5, 5], dtype=np.uint64)
    )
    assert not svdag_format.is_minimal(twin_leaves)
    # Every hash equal: the full comparison alone decides.
    monkeypatch.setattr(
        svdag_format, "_node_hashes", lambda lvl, first: np.zeros(lvl.nodes, np.uint64)
    )
    assert svdag_format.is_minimal(dag)
    assert svdag_format.is_minimal(swapped)
    assert not svdag_format.is_minimal(equal)
