"""`svdag build --encoding` and `svdag convert`: the SSVDAG file of a shared mesh answers
as its plain file, colours included, and converting either way gives the other build's
bytes."""

from __future__ import annotations

import json
import re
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


def test_a_dag_beyond_the_encoding_is_a_clear_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A DAG the ssvdag encoding cannot address (here: its long pointers made to reach 100
    instead of 2^29) fails `svdag build` and `svdag convert` with exit status 2 and a
    message naming the limit and what to do, no traceback and no output file."""
    from svdag_service.builder import ssvdag_encode

    plain, _ = build(tmp_path, "plain", "-d", "7")
    monkeypatch.setattr(ssvdag_encode, "MAX_LONG", 100)
    mesh = MESHES / "stanford_bunny.obj"
    for args, out in (
        (["build", str(mesh), "-d", "7", "--encoding", "ssvdag"], tmp_path / "a.svdag"),
        (["convert", str(plain), "--encoding", "ssvdag"], tmp_path / "b.svdag"),
    ):
        capsys.readouterr()
        assert main([*args, "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert "the ssvdag encoding cannot store this DAG" in err
        assert "use the svdag encoding or a smaller depth" in err
        assert "Traceback" not in err
        assert not out.exists()


def test_the_address_check_names_the_level(monkeypatch: pytest.MonkeyPatch) -> None:
    """A level whose last node starts past what a long pointer reaches is named, with the
    payload's size, before the payload is laid out."""
    from svdag_service.builder import ssvdag_encode
    from svdag_service.builder.reduce import dag_from_voxels
    from svdag_service.builder.symmetry import reduce_symmetric

    rng = np.random.default_rng(3)
    ordered = ssvdag_encode.order_for_file(
        reduce_symmetric(dag_from_voxels(rng.integers(0, 256, (200_000, 3)), 8))
    )
    sizes = [ssvdag_encode._node_sizes(lvl) for lvl in ordered.interior]
    assert sizes[5].shape[0] > 8192  # (level 5: more nodes than the short pointers name)
    last = int(sizes[5][:-1].sum())
    assert ordered.leaves.shape[0] < last  # (so the leaves pass the check)
    monkeypatch.setattr(ssvdag_encode, "MAX_LONG", last - 1)
    with pytest.raises(OverflowError, match=r"level 5 is [0-9,]+ halfwords, past") as caught:
        ssvdag_encode.to_payload(ordered)
    assert re.search(r"payload would be [0-9,]+ bytes", str(caught.value))
    monkeypatch.setattr(ssvdag_encode, "MAX_LONG", last)
    assert ssvdag_encode.to_payload(ordered)[0].size
