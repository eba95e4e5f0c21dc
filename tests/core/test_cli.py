"""`svdag build` and `svdag reduce`, run as users run them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from svdag import format as svdag_format
from svdag.cli import main
from tests.paths import MESHES, OCTREES

from .reference import minimal_dag_counts

STATS_KEYS = {
    "depth", "resolution", "triangles", "voxels", "grid", "levels", "svo_nodes", "dag_nodes",
    "svo_bytes", "dag_bytes", "reduction", "bits_per_voxel", "timings", "peak_rss_bytes", "device",
}  # fmt: skip


def build(tmp_path: Path, mesh: Path, *args: str) -> tuple[bytes, dict[str, Any]]:
    out = tmp_path / "out.svdag"
    stats = tmp_path / "stats.json"
    assert main(["build", str(mesh), "-o", str(out), "--stats", str(stats), *args]) == 0
    return out.read_bytes(), json.loads(stats.read_text())


def voxels_of(data: bytes) -> np.ndarray:
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    out: list[np.ndarray] = []

    def walk(level: int, node: int, corner: np.ndarray) -> None:
        if level == len(dag.interior):
            mask = int(dag.leaves[node])
            out.extend(
                corner + np.array([bit & 3, bit >> 2 & 3, bit >> 4])
                for bit in range(64)
                if mask >> bit & 1
            )
            return
        lvl = dag.interior[level]
        first = lvl.first_child()
        half = 1 << (dag.depth - level - 1)
        k = first[node]
        for c in range(8):
            if int(lvl.masks[node]) >> c & 1:
                offset = half * np.array([c & 1, c >> 1 & 1, c >> 2])
                walk(level + 1, int(lvl.children[k]), corner + offset)
                k += 1

    if dag.voxel_count():
        walk(0, 0, np.zeros(3, dtype=np.int64))
    return np.array(out, dtype=np.int64).reshape(-1, 3)


def test_bunny_build_is_a_valid_minimal_dag_with_stats(tmp_path: Path) -> None:
    data, stats = build(tmp_path, MESHES / "stanford_bunny.obj", "-d", "6")
    f = svdag_format.decode(data)
    dag = svdag_format.to_nodes(f)
    assert svdag_format.is_minimal(dag)
    assert stats.keys() >= STATS_KEYS
    assert set(stats["timings"]) >= {"load", "voxelize", "reduce", "write", "total"}
    voxels = voxels_of(data)
    assert len(voxels) == stats["voxels"] == f.header["voxels"]
    assert [lv["dag_nodes"] for lv in stats["levels"]] == minimal_dag_counts(voxels, 6)
    assert stats["dag_bytes"] == 4 * f.header["payload_words"]
    assert stats["dag_nodes"] == sum(lv["dag_nodes"] for lv in stats["levels"])
    assert stats["reduction"] == pytest.approx(stats["svo_nodes"] / stats["dag_nodes"])
    assert stats["bits_per_voxel"] == pytest.approx(8 * stats["dag_bytes"] / stats["voxels"])
    assert stats["triangles"] == 69451
    assert stats["resolution"] == 64
    assert f.header["stats"]["voxels"] == stats["voxels"]
    assert "timings" not in f.header["stats"]
    assert stats["device"]["platform"]


def test_bunny_matches_ooc_svo_builder(tmp_path: Path) -> None:
    """At 128^3 the bunny's conservative voxels are exactly ooc_svo_builder's."""
    expected = json.loads((OCTREES / "stanford_bunny128_1.expected.json").read_text())
    _, stats = build(tmp_path, MESHES / "stanford_bunny.obj", "-d", "7")
    assert stats["voxels"] == expected["voxels"]
    assert [lv["dag_nodes"] for lv in stats["levels"]] == expected["dag_nodes_per_level"]


def test_rebuilds_are_byte_identical_whatever_the_bricks(tmp_path: Path) -> None:
    mesh = MESHES / "fandisk.obj"
    first, _ = build(tmp_path, mesh, "-d", "7")
    again, _ = build(tmp_path, mesh, "-d", "7")
    bricked, _ = build(tmp_path, mesh, "-d", "7", "--brick-depth", "3")
    assert first == again == bricked


@pytest.mark.slow
def test_depth_13_rebuilds_are_byte_identical_whatever_the_bricks(tmp_path: Path) -> None:
    """The test above at 8192^3 voxels: bricks of 2048^3 (the default) and 1024^3."""
    mesh = MESHES / "fandisk.obj"
    first, stats = build(tmp_path, mesh, "-d", "13")
    bricked, _ = build(tmp_path, mesh, "-d", "13", "--brick-depth", "10")
    assert first == bricked
    assert stats["voxels"] > 8**7


@pytest.mark.parametrize("depth", [2, 3])
def test_smallest_depths(tmp_path: Path, depth: int) -> None:
    data, stats = build(tmp_path, MESHES / "suzanne.obj", "-d", str(depth))
    dag = svdag_format.to_nodes(svdag_format.decode(data))
    assert len(dag.interior) == depth - 2
    assert stats["levels"][-1]["dag_nodes"] == len(dag.leaves)
    assert 0 < stats["voxels"] <= 8**depth


def test_every_shared_mesh_builds(tmp_path: Path) -> None:
    for mesh in sorted(MESHES.glob("*.*")):
        if mesh.suffix == ".txt":
            continue
        data, stats = build(tmp_path, mesh, "-d", "5")
        assert stats["voxels"] > 0, mesh.name
        svdag_format.to_nodes(svdag_format.decode(data))


def test_single_triangle(tmp_path: Path) -> None:
    mesh = tmp_path / "one.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    data, stats = build(tmp_path, mesh, "-d", "4")
    voxels = voxels_of(data)
    # The triangle fills the z = 0 plane's lower-left half; the grid's z axis is centred on it.
    assert len(voxels) == stats["voxels"] > 16
    assert len(np.unique(voxels[:, 2])) <= 2


def test_formats_and_scenes(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    reference = None
    for kind in ("obj", "ply", "stl", "off", "glb"):
        path = tmp_path / f"box.{kind}"
        exported = box.export(file_type=kind)
        path.write_bytes(exported.encode() if isinstance(exported, str) else exported)
        data, _ = build(tmp_path, path, "-d", "5")
        voxels = voxels_of(data)
        if reference is None:
            reference = voxels
        assert np.array_equal(voxels, reference), kind
    gltf = trimesh.exchange.gltf.export_gltf(trimesh.Scene(box), embed_buffers=True)
    path = tmp_path / "box.gltf"
    path.write_bytes(gltf["model.gltf"])
    data, _ = build(tmp_path, path, "-d", "5")
    assert reference is not None
    assert np.array_equal(voxels_of(data), reference)
    # A scene of two boxes placed by transforms: flattened with the transforms applied.
    scene = trimesh.Scene()
    scene.add_geometry(box, transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    scene.add_geometry(box)
    path = tmp_path / "two.glb"
    path.write_bytes(scene.export(file_type="glb"))
    _, stats = build(tmp_path, path, "-d", "5")
    assert stats["grid"]["voxel_size"] == pytest.approx(11.0 / 32)


def test_bounds_clip(tmp_path: Path) -> None:
    mesh = MESHES / "teapot.obj"
    _, full = build(tmp_path, mesh, "-d", "6")
    _, half = build(tmp_path, mesh, "-d", "6", "--bounds", "0", "-2", "-3", "6")
    assert half["grid"] == {"origin": [0.0, -2.0, -3.0], "voxel_size": 6 / 64}
    assert 0 < half["voxels"] < full["voxels"]


def test_far_from_origin_build(tmp_path: Path) -> None:
    mesh = trimesh.load_mesh(MESHES / "suzanne.obj")
    near = tmp_path / "near.ply"
    far = tmp_path / "far.ply"

    def write_ply(path: Path) -> None:
        ply = mesh.export(file_type="ply")
        assert isinstance(ply, bytes)
        path.write_bytes(ply)

    write_ply(near)
    mesh.apply_translation([1e5, 1e5, -1e5])
    write_ply(far)
    a, _ = build(tmp_path, near, "-d", "7")
    b, _ = build(tmp_path, far, "-d", "7")
    va, vb = {tuple(v) for v in voxels_of(a).tolist()}, {tuple(v) for v in voxels_of(b).tolist()}
    assert len(va ^ vb) <= 1e-3 * len(va)


def test_tiny_mesh_far_from_origin_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mesh = tmp_path / "far.obj"
    mesh.write_bytes(b"v 1e16 0 0\nv 1e16 1 0\nv 1e16 0 1\nf 1 2 3\n")
    assert main(["build", str(mesh), "-d", "8", "-o", str(tmp_path / "o.svdag")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "too small" in err, err
    assert not (tmp_path / "o.svdag").exists()


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.obj", None, "cannot read"),
        ("empty.obj", b"", "empty"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("mesh.xyz", b"0 0 0\n1 1 1\n", "unsupported mesh type"),
        ("mesh.dae", b"<COLLADA/>", "unsupported mesh type"),
        ("bad.ply", b"ply\nformat nonsense\n", "cannot parse"),
        ("bad.glb", b"glTF\x02\x00\x00\x00garbage", "cannot parse"),
        ("nan.obj", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    content: bytes | None,
    message: str,
) -> None:
    mesh = tmp_path / name
    if content is not None:
        mesh.write_bytes(content)
    out = tmp_path / "out.svdag"
    stats = tmp_path / "s.json"
    assert main(["build", str(mesh), "-o", str(out), "--stats", str(stats)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert message in err, err
    assert not out.exists()
    assert not stats.exists()


@pytest.mark.parametrize(
    "args",
    [
        ["-d", "1"],
        ["--bounds", "0", "0", "0", "0"],
        ["--bounds", "0", "0", "0", "nan"],
        ["--bounds", "1e17", "0", "0", "1"],
    ],
)
def test_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str]) -> None:
    out = tmp_path / "o.svdag"
    assert main(["build", str(MESHES / "suzanne.obj"), "-o", str(out), *args]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not out.exists()


def test_console_script(tmp_path: Path) -> None:
    out = tmp_path / "s.svdag"
    run = subprocess.run(
        [
            Path(sys.executable).parent / "svdag",
            "build",
            str(MESHES / "suzanne.obj"),
            "-d",
            "4",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert run.stderr == ""  # quiet when stderr is not a terminal
    svdag_format.to_nodes(svdag_format.decode(out.read_bytes()))
    bad = subprocess.run(
        [Path(sys.executable).parent / "svdag", "build", str(tmp_path / "nope.obj")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1
