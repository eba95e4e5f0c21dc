"""`svdag build --encoding` and `svdag convert`: the SSVDAG file of a shared mesh answers
as its plain file, colours included, and converting either way gives the other build's
bytes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from svdag import DAG
from svdag.cli import main
from tests.paths import MESHES


def build(tmp_path: Path, name: str, *args: str) -> tuple[Path, dict[str, Any]]:
    out = tmp_path / f"{name}.svdag"
    stats = tmp_path / f"{name}.json"
    mesh = MESHES / "stanford_bunny.obj"
    assert main(["build", str(mesh), "-o", str(out), "--stats", str(stats), *args]) == 0
    return out, json.loads(stats.read_text())


def convert(tmp_path: Path, source: Path, encoding: str, name: str) -> Path:
    out = tmp_path / f"{name}.svdag"
    assert main(["convert", str(source), "--encoding", encoding, "-o", str(out)]) == 0
    return out


def same_answers(plain: DAG, sym: DAG) -> None:
    rng = np.random.default_rng(5)
    assert np.array_equal(sym.to_dense(), plain.to_dense())
    assert sym.voxel_count() == plain.voxel_count()
    lo, size = np.asarray(plain.grid.origin), plain.grid.voxel_size * plain.resolution
    points = lo + rng.uniform(-0.1, 1.1, size=(5000, 3)) * size
    assert np.array_equal(sym.contains(points), plain.contains(points))
    origins = lo + rng.uniform(-0.5, 1.5, size=(400, 3)) * size
    directions = lo + rng.uniform(0, 1, size=(400, 3)) * size - origins
    t0, v0 = plain.raycast(origins, directions)
    t1, v1 = sym.raycast(origins, directions)
    assert np.array_equal(v1, v0)
    assert np.array_equal(t1, t0)


def test_bunny_in_both_encodings_and_converted(tmp_path: Path) -> None:
    plain_path, plain_stats = build(tmp_path, "plain", "-d", "8")
    sym_path, stats = build(tmp_path, "sym", "-d", "8", "--encoding", "ssvdag")
    plain, sym = DAG.load(plain_path), DAG.load(sym_path)
    assert plain_stats["encoding"] == "svdag"
    assert stats["encoding"] == "ssvdag"
    assert sym.header["encoding"] == "ssvdag"
    assert stats["svdag_bytes"] == plain.nbytes == plain_stats["dag_bytes"]
    assert stats["dag_bytes"] == sym.nbytes < 0.7 * plain.nbytes
    assert stats["symmetry_ratio"] == pytest.approx(sym.nbytes / plain.nbytes)
    assert set(stats["timings"]) >= {"load", "voxelize", "reduce", "write", "total"}
    same_answers(plain, sym)
    assert sym.stats["svdag_bytes"] == stats["svdag_bytes"]
    # The builder's file in the other encoding, byte for byte.
    assert convert(tmp_path, plain_path, "ssvdag", "c1").read_bytes() == sym_path.read_bytes()
    assert convert(tmp_path, sym_path, "svdag", "c2").read_bytes() == plain_path.read_bytes()
    assert convert(tmp_path, sym_path, "ssvdag", "c3").read_bytes() == sym_path.read_bytes()


def test_colours_survive_the_ssvdag_encoding(tmp_path: Path) -> None:
    plain_path, _ = build(tmp_path, "plain", "-d", "6", "--colors")
    sym_path, stats = build(tmp_path, "sym", "-d", "6", "--colors", "--encoding", "ssvdag")
    plain, sym = DAG.load(plain_path), DAG.load(sym_path)
    assert sym.has_colors
    assert stats["colors"]["count"] == plain.voxels
    voxels = np.concatenate(list(plain.iter_voxels()))
    assert np.array_equal(sym.colors(voxels), plain.colors(voxels))
    assert convert(tmp_path, plain_path, "ssvdag", "c").read_bytes() == sym_path.read_bytes()


def test_bad_encoding_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mesh = MESHES / "suzanne.obj"
    with pytest.raises(SystemExit) as exc:
        main(["build", str(mesh), "-o", str(tmp_path / "x.svdag"), "--encoding", "zip"])
    assert exc.value.code == 2
    bad = tmp_path / "bad.svdag"
    bad.write_bytes(b"SVDAG\r\n\x1a" + bytes(8))
    assert main(["convert", str(bad), "--encoding", "ssvdag", "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"svdag: {bad}: ")
    assert not (tmp_path / "o").exists()
