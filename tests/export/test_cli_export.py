"""``svdag export IN.svdag --to vdb|hashdag|binvox -o OUT``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from svdag import DAG
from svdag.cli import main
from svdag.export import export_binvox, export_hashdag, export_hashdag_colors
from svdag_service.builder.reduce import dag_from_voxels
from tests.export.conftest import read_vdb


@pytest.fixture
def dag_file(random_dags: dict[str, DAG], tmp_path: Path) -> Path:
    path = tmp_path / "grid.svdag"
    random_dags["d5"].save(path)
    return path


def test_binvox_and_hashdag_are_the_library_bytes(
    dag_file: Path, random_dags: dict[str, DAG], capsys: pytest.CaptureFixture[str]
) -> None:
    folder = dag_file.parent
    assert main(["export", str(dag_file), "--to", "binvox", "-o", str(folder / "a.binvox")]) == 0
    assert main(["export", str(dag_file), "--to", "hashdag", "-o", str(folder / "a")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{folder / 'a.binvox'}: binvox, ")
    assert out[1].startswith(f"{folder / 'a.basic_dag.dag.bin'}: hashdag, ")
    export_binvox(random_dags["d5"], folder / "b.binvox")
    export_hashdag(random_dags["d5"], folder / "b.bin")
    assert (folder / "a.binvox").read_bytes() == (folder / "b.binvox").read_bytes()
    assert (folder / "a.basic_dag.dag.bin").read_bytes() == (folder / "b.bin").read_bytes()
    assert not (folder / "a.basic_dag.uncompressed_colors.bin").exists()  # no colours


def test_hashdag_with_colours_writes_both_files(
    random_dags: dict[str, DAG], tmp_path: Path
) -> None:
    dag = random_dags["d5-colors"]
    source = tmp_path / "c.svdag"
    dag.save(source)
    assert main(["export", str(source), "--to", "hashdag", "-q"]) == 0  # default: beside IN
    export_hashdag_colors(dag, tmp_path / "expected.bin")
    written = (tmp_path / "c.basic_dag.uncompressed_colors.bin").read_bytes()
    assert written == (tmp_path / "expected.bin").read_bytes()
    assert (tmp_path / "c.basic_dag.dag.bin").is_file()


def test_vdb(openvdb_python: str, dag_file: Path, random_dags: dict[str, DAG]) -> None:
    out = dag_file.with_suffix(".vdb")
    assert main(["export", str(dag_file), "--to", "vdb", "-q"]) == 0
    found = read_vdb(openvdb_python, out, dag_file.parent)
    assert found["info"][0]["active"] == random_dags["d5"].voxels


def test_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.svdag"
    bad.write_bytes(b"not a dag at all")
    assert main(["export", str(bad), "--to", "binvox"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "bad.svdag" in err
    assert main(["export", str(tmp_path / "missing.svdag"), "--to", "binvox"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.svdag"]


def test_a_binvox_too_large_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "big.svdag"
    DAG.from_nodes(dag_from_voxels(np.array([[1, 2, 3]]), 11)).save(source)
    assert main(["export", str(source), "--to", "binvox"]) == 1
    assert "above the largest it exports, 1024^3" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["big.svdag"]


def test_console_script(dag_file: Path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "svdag.cli", "export", str(dag_file), "--to", "binvox"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert dag_file.with_suffix(".binvox").is_file()
