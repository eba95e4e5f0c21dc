"""`svdag reduce` on ooc_svo_builder octrees: the shared ones and ones written here."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from svdag import format as svdag_format
from svdag.cli import main
from svdag_service.builder.octree import RECORD
from tests.paths import OCTREES

from .reference import minimal_dag_counts


def write_octree(path: Path, voxels: np.ndarray, depth: int) -> None:
    """Write voxels as ooc_svo_builder does: children before parents, root last."""
    records: list[tuple[int, int, list[int]]] = []

    def node(level: int, corner: np.ndarray, inside: np.ndarray) -> int:
        if level == depth:
            records.append((1, 0, [-1] * 8))
            return len(records) - 1
        half = 1 << (depth - level - 1)
        children = {}
        for c in range(8):
            lo = corner + half * np.array([c & 1, c >> 1 & 1, c >> 2])
            sel = np.all((inside >= lo) & (inside < lo + half), axis=1)
            if sel.any():
                children[c] = node(level + 1, lo, inside[sel])
        base = min(children.values())
        records.append((0, base, [children[c] - base if c in children else -1 for c in range(8)]))
        return len(records) - 1

    node(0, np.zeros(3, dtype=np.int64), voxels)
    arr = np.zeros(len(records), dtype=RECORD)
    for i, (data, base, offs) in enumerate(records):
        arr[i] = (data, base, offs)
    path.with_suffix(".octreenodes").write_bytes(arr.tobytes())
    path.write_text(
        f"#octreeheader 1\ngridlength {1 << depth}\nn_nodes {len(records)}\nn_data 2\nEND\n"
    )


def reduce(tmp_path: Path, octree: Path) -> tuple[bytes, dict[str, Any]]:
    out, stats = tmp_path / "r.svdag", tmp_path / "r.json"
    assert main(["reduce", str(octree), "-o", str(out), "--stats", str(stats)]) == 0
    return out.read_bytes(), json.loads(stats.read_text())


@pytest.mark.parametrize("name", sorted(p.stem for p in OCTREES.glob("*.octree")))
def test_shared_octrees(tmp_path: Path, name: str) -> None:
    expected = json.loads((OCTREES / f"{name}.expected.json").read_text())
    data, stats = reduce(tmp_path, OCTREES / f"{name}.octree")
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    assert dag.level_nodes() == expected["dag_nodes_per_level"]
    assert stats["voxels"] == expected["voxels"] == dag.voxel_count()
    assert svdag_format.is_minimal(dag)


@pytest.mark.parametrize("depth", [2, 3, 5])
def test_written_octrees(tmp_path: Path, depth: int) -> None:
    rng = np.random.default_rng(depth)
    n = 1 << depth
    motif = rng.integers(0, min(n, 4), (6, 3))
    voxels = np.unique(
        np.concatenate([motif + 4 * rng.integers(0, max(n // 4, 1), (1, 3)) for _ in range(8)]) % n,
        axis=0,
    )
    octree = tmp_path / "known.octree"
    write_octree(octree, voxels, depth)
    data, stats = reduce(tmp_path, octree)
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    assert stats["voxels"] == len(voxels)
    assert dag.level_nodes() == minimal_dag_counts(voxels, depth)


def broken_cases(tmp_path: Path) -> dict[str, Path]:
    voxels = np.array([[0, 0, 0], [3, 2, 1], [7, 7, 7]])
    good = tmp_path / "good.octree"
    write_octree(good, voxels, 3)
    nodes = good.with_suffix(".octreenodes").read_bytes()
    header = good.read_text()
    cases: dict[str, tuple[str, bytes | None]] = {
        "truncated": (header, nodes[:-5]),
        "no_nodes_file": (header, None),
        "bad_magic": (header.replace("#octreeheader", "#header"), nodes),
        "no_end": (header.replace("END\n", ""), nodes),
        "not_power_of_two": (header.replace("gridlength 8", "gridlength 6"), nodes),
        "count_mismatch": (header.replace("n_nodes", "n_nodes 1\nx"), nodes),
    }
    arr = np.frombuffer(nodes, dtype=RECORD).copy()
    arr[-1]["base"] = 10**6
    cases["pointer_out_of_range"] = (header, arr.tobytes())
    arr = np.frombuffer(nodes, dtype=RECORD).copy()
    arr[0]["offsets"][0] = 5  # a voxel-level node pointing further down
    arr[0]["base"] = 0
    cases["too_deep"] = (header, arr.tobytes())
    paths = {}
    for name, (text, body) in cases.items():
        path = tmp_path / f"{name}.octree"
        path.write_text(text)
        if body is not None:
            path.with_suffix(".octreenodes").write_bytes(body)
        paths[name] = path
    return paths


def test_malformed_octrees_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name, path in broken_cases(tmp_path).items():
        out = tmp_path / f"{name}.svdag"
        assert main(["reduce", str(path), "-o", str(out)]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1, (name, err)
        assert not out.exists(), name
