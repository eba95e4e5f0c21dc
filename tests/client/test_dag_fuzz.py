"""The .svdag reader fuzzed: truncated, bit-flipped and rewritten files give FormatError only."""

from __future__ import annotations

import json
import struct
import zlib
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from svdag import DAG, FormatError
from svdag import format as svdag_format
from svdag_service.builder.reduce import dag_from_voxels


def _sample(depth: int, count: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    ijk = rng.integers(0, 1 << depth, (count, 3))
    return DAG.from_nodes(dag_from_voxels(ijk, depth), origin=(0.5, -1.0, 2.0)).to_bytes()


FILES = [_sample(2, 5, 1), _sample(2, 0, 2), _sample(3, 20, 3), _sample(5, 60, 4), _sample(6, 0, 5)]
FUZZ = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)


def split(data: bytes) -> tuple[dict[str, Any], bytes]:
    (hlen,) = struct.unpack("<Q", data[8:16])
    return json.loads(data[16 : 16 + hlen]), data[16 + hlen :]


def join(header_text: bytes, payload: bytes) -> bytes:
    header_text += b" " * (-len(header_text) % 8)
    return svdag_format.MAGIC + struct.pack("<Q", len(header_text)) + header_text + payload


def with_crc(header: dict[str, Any], payload: bytes) -> bytes:
    header = {**header, "payload_crc32": zlib.crc32(payload)}
    return join(json.dumps(header).encode(), payload)


def check(data: bytes) -> None:
    """Load; a file that loads must answer every query consistently."""
    try:
        dag = DAG.load(data)
    except FormatError as exc:  # the input may load or not: a refusal must say why
        assert str(exc)  # noqa: PT017
        return
    rng = np.random.default_rng(0)
    n = dag.resolution
    points = dag.grid.voxel_center(rng.integers(0, n, (64, 3)))
    dag.contains(points)
    t, voxel = dag.raycast(points, rng.normal(size=(64, 3)))
    hit = np.isfinite(t)
    assert np.all(dag.contains(dag.grid.voxel_center(voxel[hit])))
    assert sum(len(c) for c in dag.iter_voxels()) == dag.voxels
    if n <= 64:
        assert int(dag.to_dense().sum()) == dag.voxels


@FUZZ
@given(st.sampled_from(FILES), st.data())
def test_truncated(data: bytes, draw: st.DataObject) -> None:
    cut = draw.draw(st.integers(0, len(data) - 1))
    try:
        DAG.load(data[:cut])
    except FormatError:
        return
    raise AssertionError(f"a file cut to {cut} of {len(data)} bytes loaded")


@FUZZ
@given(st.sampled_from(FILES), st.lists(st.integers(0, 2**31), min_size=1, max_size=4))
def test_bit_flips(data: bytes, flips: list[int]) -> None:
    buf = bytearray(data)
    for f in flips:
        bit = f % (8 * len(buf))
        buf[bit // 8] ^= 1 << (bit % 8)
    check(bytes(buf))


@FUZZ
@given(st.sampled_from(FILES), st.lists(st.integers(0, 2**31), min_size=1, max_size=4))
def test_payload_bit_flips_with_a_fixed_crc(data: bytes, flips: list[int]) -> None:
    """The crc made right again, so that the structural checks are what must catch it."""
    header, payload = split(data)
    buf = bytearray(payload)
    for f in flips:
        bit = f % (8 * len(buf))
        buf[bit // 8] ^= 1 << (bit % 8)
    check(with_crc(header, bytes(buf)))


@FUZZ
@given(st.sampled_from(FILES), st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=3))
def test_payload_words_rewritten(data: bytes, values: list[int]) -> None:
    header, payload = split(data)
    words = np.frombuffer(payload, dtype="<u4").copy()
    for i, value in enumerate(values):
        words[(value + i * 7919) % len(words)] = value
    check(with_crc(header, words.tobytes()))


SPECIAL = st.sampled_from([0, 1, -1, 2, 3, 30, 31, 2**32, 2**64, 10**400, 1e308, -0.0, 0.5, True])
JSON = st.recursive(
    st.none()
    | st.booleans()
    | SPECIAL
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=10,
)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


@FUZZ
@given(st.sampled_from(FILES), st.data(), JSON)
def test_header_values_replaced(data: bytes, draw: st.DataObject, value: Any) -> None:
    header, payload = split(data)
    path = draw.draw(st.sampled_from(_paths(header)))
    target: Any = header
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    check(with_crc(header, payload))


@st.composite
def level_tables(draw: st.DrawFn) -> bytes:
    """A header consistent with its payload, over random levels and small random words."""
    depth = draw(st.integers(2, 5))
    sizes = draw(
        st.lists(
            st.tuples(st.integers(0, 4), st.integers(0, 12)), min_size=depth - 1, max_size=depth - 1
        )
    )
    levels, offset = [], 0
    for nodes, words in sizes:
        levels.append({"nodes": nodes, "offset": offset, "words": words})
        offset += words
    small = st.integers(0, max(offset, 1) + 2) | st.integers(0, 255) | st.integers(0, 2**32 - 1)
    words_list = draw(st.lists(small, min_size=offset, max_size=offset))
    payload = np.array(words_list, dtype="<u4").tobytes()
    header = {
        "format": "svdag",
        "version": 1,
        "depth": depth,
        "leaf": "4x4x4",
        "levels": levels,
        "payload_words": offset,
        "voxels": draw(st.integers(0, 64)),
        "grid": {"origin": [0.0, 0.0, 0.0], "voxel_size": 1.0},
    }
    return with_crc(header, payload)


@FUZZ
@given(level_tables())
def test_random_level_tables(data: bytes) -> None:
    check(data)


@FUZZ
@given(st.sampled_from(FILES), st.binary(max_size=64) | st.text(max_size=64).map(str.encode))
def test_header_text_replaced(data: bytes, text: bytes) -> None:
    _, payload = split(data)
    check(join(text, payload))


def test_pathological_headers() -> None:
    _, payload = split(FILES[3])
    for text in (
        b"[" * 100_000 + b"]" * 100_000,
        b'{"depth": ' + b"1" * 5000 + b"}",
        b'{"a": NaN}',
        b"\xff\xfe",
    ):
        check(join(text, payload))
    header, payload = split(FILES[3])
    for key, value in (("origin", [10**400, 0, 0]), ("voxel_size", 10**400)):
        grid = {**header["grid"], key: value}
        try:
            DAG.load(with_crc({**header, "grid": grid}, payload))
        except FormatError:
            continue
        raise AssertionError(f"grid {key} {value} loaded")
    words = [{"nodes": 1, "offset": 0, "words": 0} for _ in header["levels"]]
    empty_levels = {**header, "levels": words, "payload_words": 0, "voxels": 0}
    try:
        DAG.load(with_crc(empty_levels, b""))
    except FormatError:
        return
    raise AssertionError("a file without payload loaded")
