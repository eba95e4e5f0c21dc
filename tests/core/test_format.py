"""The .svdag writer and reader against docs/format.md: version 1, and version 2 with
its sections (subtree counts, colours) and their hostile variants."""

from __future__ import annotations

import json
import re
import struct
import zlib
from typing import Any

import numpy as np
import pytest

from svdag import DAG, FormatError, colors, sections
from svdag import format as svdag_format
from svdag import nodes as svdag_nodes
from svdag.voxel_order import depth_first_key, subtree_counts
from svdag_service.builder.reduce import dag_from_voxels
from tests.paths import REPO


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


# ----------------------------------------------------------------------------- version 2


def colored_sample(depth: int = 5, max_error: int = 0, seed: int = 3) -> tuple[bytes, bytes]:
    """A version 2 file of random voxels coloured by position, and its colour stream."""
    rng = np.random.default_rng(seed)
    voxels = np.unique(rng.integers(0, 1 << depth, (300, 3)), axis=0)
    ordered = voxels[np.argsort(depth_first_key(voxels, depth), kind="stable")]
    stream = colors.encode((ordered * 9 % 256).astype(np.uint8), max_error)
    data = svdag_format.encode(
        dag_from_voxels(voxels, depth),
        voxels=len(voxels),
        origin=(1.0, -2.0, 0.5),
        voxel_size=0.25,
        extra={"k": 1},
        colors=stream,
    )
    return data, stream


def split(data: bytes) -> tuple[dict[str, Any], bytes, bytes]:
    """A file's header object, payload and the bytes after the payload."""
    (hlen,) = struct.unpack("<Q", data[8:16])
    header = json.loads(data[16 : 16 + hlen])
    end = 16 + hlen + 4 * header["payload_words"]
    return header, data[16 + hlen : end], data[end:]


def join(header: dict[str, Any], payload: bytes, tail: bytes) -> bytes:
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return svdag_format.MAGIC + struct.pack("<Q", len(text)) + text + payload + tail


def relaid(header: dict[str, Any], payload: bytes, bodies: dict[str, bytes]) -> bytes:
    """The file with these section bodies, laid out by docs/format.md (version 2): the
    area at the payload's end rounded up to 8 bytes, each section at the next multiple
    of 8, offsets, lengths and CRCs rewritten."""
    area = b""
    entries = []
    for name, body in bodies.items():
        area += bytes(-len(area) % 8)
        entries.append(
            {"name": name, "offset": len(area), "length": len(body), "crc32": zlib.crc32(body)}
        )
        area += body
    tail = bytes(-len(payload) % 8) + area if entries else b""
    return join(dict(header, sections=entries), payload, tail)


def bodies_of(data: bytes) -> dict[str, bytes]:
    header, payload, tail = split(data)
    area = tail[-len(payload) % 8 :]
    return {s["name"]: area[s["offset"] : s["offset"] + s["length"]] for s in header["sections"]}


def test_v2_layout_and_round_trip() -> None:
    data, stream = colored_sample()
    header, payload, tail = split(data)
    assert header["version"] == 2
    assert list(header)[-4:] == ["sections", "counts", "colors", "k"]
    assert header["colors"] == {
        "codec": "svcc1",
        "max_error": 0,
        "space": "srgb8",
        "count": header["voxels"],
    }
    assert [s["name"] for s in header["sections"]] == ["counts", "colors"]
    assert relaid(header, payload, bodies_of(data)) == data  # the spec's layout, exactly
    assert bodies_of(data)["colors"] == stream
    f = svdag_format.decode(data)
    dag = svdag_format.to_nodes(f)
    assert f.colors == stream
    assert f.counts is not None
    for mine, real in zip(f.counts, subtree_counts(dag), strict=True):
        np.testing.assert_array_equal(mine, real)
    v1, _ = sample_of(dag, header["voxels"])
    assert data.startswith(v1[:8])
    assert split(v1)[1] == payload  # the payload is version 1's
    again = svdag_format.encode(
        dag,
        voxels=header["voxels"],
        origin=(1.0, -2.0, 0.5),
        voxel_size=0.25,
        extra={"k": 1},
        colors=stream,
    )
    assert again == data
    assert tail


def sample_of(dag: svdag_format.DagNodes, voxels: int) -> tuple[bytes, bytes]:
    kwargs: dict[str, Any] = {"voxels": voxels, "origin": (1.0, -2.0, 0.5), "voxel_size": 0.25}
    return svdag_format.encode(dag, **kwargs), svdag_format.encode(dag, colors=None, **kwargs)


def test_without_colours_the_file_is_version_1_byte_for_byte() -> None:
    data, _ = sample()
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    plain = svdag_format.encode(
        dag, voxels=dag.voxel_count(), origin=(1.0, -2.0, 0.5), voxel_size=0.25, extra={"k": 1}
    )
    none = svdag_format.encode(
        dag,
        voxels=dag.voxel_count(),
        origin=(1.0, -2.0, 0.5),
        voxel_size=0.25,
        extra={"k": 1},
        colors=None,
    )
    assert plain == none == data
    f = svdag_format.decode(none)
    assert f.colors is None
    assert f.counts is None
    assert "sections" not in f.header


def _hex_dumps() -> list[bytes]:
    """The files of docs/format.md's hex dumps, in the page's order."""
    text = (REPO / "docs" / "format.md").read_text()
    dumps = []
    for block in re.findall(r"```text\n(.*?)```", text, flags=re.DOTALL):
        if not block.startswith("00000000  53 56 44 41 47"):
            continue
        dumps.append(bytes.fromhex("".join(line[10:57] for line in block.splitlines())))
    return dumps


def test_the_format_pages_examples_are_the_encoders_bytes() -> None:
    v1_dump, v2_dump = _hex_dumps()
    dag = dag_from_voxels(np.array([[1, 2, 3], [1, 6, 7]]), 3)
    grid: dict[str, Any] = {"voxels": 2, "origin": (0.0, 0.0, 0.0), "voxel_size": 0.25}
    assert svdag_format.encode(dag, **grid) == v1_dump
    rgb = np.array([[200, 30, 30], [30, 60, 200]], dtype=np.uint8)
    assert svdag_format.encode(dag, colors=colors.encode(rgb, 0), **grid) == v2_dump
    assert svdag_format.decode(v2_dump).colors == colors.encode(rgb, 0)


def test_a_version_1_reader_names_version_2() -> None:
    data, _ = colored_sample()
    with pytest.raises(FormatError, match=r"^unsupported version 2 \(this reader knows 1\)$"):
        svdag_format.decode(data, versions=(1,))
    header, payload, tail = split(data)
    with pytest.raises(FormatError, match=r"^unsupported version 3 \(this reader knows 1, 2\)$"):
        svdag_format.decode(join(dict(header, version=3), payload, tail))
    plain, _ = sample()
    assert svdag_format.decode(plain, versions=(1,)).header["version"] == 1


def test_the_writer_checks_the_stream() -> None:
    data, stream = colored_sample()
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    kwargs: dict[str, Any] = {"origin": (0.0, 0.0, 0.0), "voxel_size": 1.0}
    with pytest.raises(ValueError, match="holds"):
        svdag_format.encode(dag, voxels=dag.voxel_count() + 1, colors=stream, **kwargs)
    with pytest.raises(ValueError, match="SVCC"):
        svdag_format.encode(dag, voxels=dag.voxel_count(), colors=b"RGB8" + stream[4:], **kwargs)
    for key in ("sections", "counts", "colors"):
        with pytest.raises(ValueError, match="reserved"):
            svdag_format.encode(dag, voxels=dag.voxel_count(), extra={key: 1}, **kwargs)


def _counts_at_width(data: bytes, level: int, width: int) -> bytes:
    """``data`` with one level of its counts section stored ``width`` bytes wide."""
    header, payload, _ = split(data)
    f = svdag_format.decode(data)
    assert f.counts is not None
    widths = list(header["counts"]["widths"])
    widths[level] = width
    parts = []
    for counts, w in zip(f.counts[:-1], widths, strict=True):
        raw = counts.astype(f"<u{w}").tobytes()
        parts.append(raw + bytes(-len(raw) % 8))
    bodies = dict(bodies_of(data), counts=b"".join(parts))
    return relaid(dict(header, counts={"widths": widths}), payload, bodies)


def _lying_counts(data: bytes) -> bytes:
    header, payload, _ = split(data)
    counts = bytearray(bodies_of(data)["counts"])
    counts[8] += 1  # level 1, node 0 (the root's level is one count and 4 bytes of padding)
    return relaid(header, payload, dict(bodies_of(data), counts=bytes(counts)))


def _short_stream(data: bytes) -> bytes:
    header, payload, _ = split(data)
    fewer = colors.decode(bodies_of(data)["colors"])[:-1]
    return relaid(header, payload, dict(bodies_of(data), colors=colors.encode(fewer, 0)))


def _edit_section(data: bytes, index: int, **changes: Any) -> bytes:
    header, payload, tail = split(data)
    entries = [dict(s) for s in header["sections"]]
    entries[index].update(changes)
    return join(dict(header, sections=entries), payload, tail)


def _edit_key(data: bytes, key: str, value: Any) -> bytes:
    header, payload, tail = split(data)
    return join(dict(header, **{key: value}), payload, tail)


def _without(data: bytes, name: str, *, keep_key: bool = False) -> bytes:
    header, payload, _ = split(data)
    bodies = {k: v for k, v in bodies_of(data).items() if k != name}
    if not keep_key:
        header = {k: v for k, v in header.items() if k != name}
    return relaid(header, payload, bodies)


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0x40]) + data[at + 1 :]


def _hostile_cases(data: bytes) -> list[tuple[bytes, str]]:
    """(file, the start of the reader's message) for each broken rule of version 2."""
    header, payload, tail = split(data)
    colors_meta = header["colors"]
    at = len(data) - len(bodies_of(data)["colors"])
    bodies = bodies_of(data)
    stream = bodies["colors"]
    return [
        (_edit_key(data, "sections", {"counts": 0}), "header 'sections' must be a list"),
        (_edit_section(data, 1, name=7), "section 1: 'name' must be a string"),
        (_edit_section(data, 1, offset=-8), "section 1: negative offset or length"),
        (_edit_section(data, 1, name="counts"), "section 'counts' is named twice"),
        (_without(data, "colors", keep_key=True), "header 'colors' but no 'colors' section"),
        (_edit_key(data, "counts", {"widths": [4]}), "counts: 1 widths for 3 interior levels"),
        (_edit_key(data, "counts", {"widths": [4, 5, 4]}), "counts: level 1 width 5 is not 4"),
        (_edit_key(data, "colors", dict(colors_meta, codec="svcc9")), "colors: unknown codec"),
        (_edit_key(data, "colors", dict(colors_meta, space="rgba16")), "colors: unknown colour"),
        (_edit_key(data, "colors", dict(colors_meta, max_error=300)), "colors: max_error 300"),
        (_edit_key(data, "colors", dict(colors_meta, count=1)), "colors: count 1 != voxels"),
        (_without(data, "counts"), "section 'colors' needs a 'counts' section"),
        (data[: at - 8], "section 'counts' (bytes"),
        (data[:-1], "section 'colors' (bytes"),
        (_edit_section(data, 1, length=len(stream) + 8), "section 'colors' (bytes"),
        (_edit_section(data, 1, offset=4), "section 'colors': offset 4 is not a multiple"),
        (_edit_section(data, 1, offset=0), "section 'colors' overlaps section 'counts'"),
        (join(*_gap(header, payload, tail)), "section 'colors' at"),
        (data + bytes(8), "the file has 8 bytes after its last section"),
        (relaid(header, payload, dict(bodies, counts=bodies["counts"][:-8])), "counts: sect"),
        (_flip(data, len(data) - 1), "section 'colors' crc32"),
        (_flip(data, at - 8), "section 'counts' crc32"),
        (_counts_at_width(data, 1, 8), "counts: level 1 is 8 bytes wide"),
        (_lying_counts(data), "counts: level 1 node 0 holds"),
        (_short_stream(data), "colors: the stream holds"),
        (_edit_key(data, "colors", dict(colors_meta, max_error=3)), "colors: the stream's max"),
        (relaid(header, payload, dict(bodies_of(data), colors=b"SVCX" + stream[4:])), "not a"),
        (data[: 16 + len(data) - len(payload) - len(tail) - 8], "payload is"),
    ]


def _gap(
    header: dict[str, Any], payload: bytes, tail: bytes
) -> tuple[dict[str, Any], bytes, bytes]:
    """The colours 8 bytes later than they should be (8 zero bytes before them)."""
    entries = [dict(s) for s in header["sections"]]
    cut = len(tail) - entries[1]["length"]
    entries[1]["offset"] += 8
    return dict(header, sections=entries), payload, tail[:cut] + bytes(8) + tail[cut:]


def test_hostile_version_2_files_raise_format_errors_naming_the_problem() -> None:
    data, _ = colored_sample()
    assert svdag_format.to_nodes(svdag_format.decode(data))
    for case, message in _hostile_cases(data):
        with pytest.raises(FormatError, match="^" + re.escape(message)):
            svdag_format.to_nodes(svdag_format.decode(case))
        with pytest.raises(FormatError):
            DAG.load(case)


def test_padding_must_be_zero() -> None:
    # Depth 3, two voxels: W = 5 (4 bytes of padding after the payload); the root's
    # count is 4 bytes padded to 8.
    dag = dag_from_voxels(np.array([[1, 2, 3], [1, 6, 7]]), 3)
    stream = colors.encode(np.zeros((2, 3), np.uint8), 0)
    data = svdag_format.encode(dag, voxels=2, origin=(0.0, 0.0, 0.0), voxel_size=1.0, colors=stream)
    header, payload, tail = split(data)
    assert len(payload) % 8 == 4
    after_payload = join(header, payload, b"\1" + tail[1:])
    with pytest.raises(FormatError, match=r"^nonzero padding after the payload"):
        svdag_format.decode(after_payload)
    counts = bytearray(bodies_of(data)["counts"])
    counts[7] = 1
    padded = relaid(header, payload, dict(bodies_of(data), counts=bytes(counts)))
    with pytest.raises(FormatError, match=r"^counts: nonzero padding after level 0"):
        svdag_format.decode(padded)


def test_crc_checks_can_be_skipped() -> None:
    data, stream = colored_sample()
    broken = _flip(data, len(data) - 1)
    f = svdag_format.decode(broken, check_crc=False)
    assert f.colors is not None
    assert f.colors[:-1] == stream[:-1]


@pytest.mark.parametrize("depth", [2, 3, 6])
def test_v2_at_every_depth_and_the_empty_grid(depth: int) -> None:
    for n in (0, 200):
        voxels = np.unique(np.random.default_rng(n).integers(0, 1 << depth, (n, 3)), axis=0)
        voxels = voxels.reshape(-1, 3)
        stream = colors.encode(np.full((len(voxels), 3), 7, np.uint8), 0)
        dag = dag_from_voxels(voxels, depth)
        data = svdag_format.encode(
            dag, voxels=len(voxels), origin=(0.0, 0.0, 0.0), voxel_size=1.0, colors=stream
        )
        f = svdag_format.decode(data)
        svdag_format.to_nodes(f)
        assert f.colors == stream
        assert f.counts is not None
        assert int(f.counts[0][0]) == len(voxels)
        assert DAG.load(data).has_colors


def test_wide_counts_are_written_eight_bytes_wide() -> None:
    wide = np.array([0, 1, 2**32 - 1], dtype=np.uint64)
    assert sections.count_width(wide) == 4
    assert sections.count_width(wide + np.uint64(1)) == 8
    packed = sections.pack_counts([wide, wide + np.uint64(1)], [4, 8])
    assert len(packed) == 16 + 24
    assert np.frombuffer(packed[16:], "<u8").tolist() == [1, 2, 2**32]


def test_flipped_bytes_after_the_payload_are_format_errors_or_harmless() -> None:
    """Any byte of the sections or the header changed, CRCs not checked: the reader
    either refuses the file with a FormatError or reads a file that passes every check."""
    data, _ = colored_sample(depth=4)
    _header, payload, tail = split(data)
    rng = np.random.default_rng(4)
    after = len(data) - len(tail)
    positions = np.concatenate(
        [rng.integers(16, after - len(payload), 150), rng.integers(after, len(data), 400)]
    )
    for at in positions.tolist():
        case = data[:at] + bytes([data[at] ^ int(rng.integers(1, 256))]) + data[at + 1 :]
        try:
            f = svdag_format.decode(case, check_crc=False)
            svdag_format.to_nodes(f)
        except FormatError:
            continue
