"""The wheel users install: built from this tree, installed (not editable) into a fresh
virtual environment, and run as ``svdag serve`` with a worker through one build.

The fresh environment sees the test environment's third-party packages through a
``.pth`` path entry (no download at test time) but not its editable ``svdag``: a path
entry loads no ``.pth`` of the folder it names, so the editable finder stays off and
every ``svdag`` module comes from the wheel.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from svdag import format as svdag_format
from tests.live_service import Service
from tests.paths import MESHES, REPO


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Built from a copy: setuptools keeps build/ in the source tree, and a stale module
    # left there by an earlier build would end up in the wheel.
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        if (REPO / name).exists():
            shutil.copy2(REPO / name, source / name)
    for folder in ("client", "service", "opencl"):
        shutil.copytree(
            REPO / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__")
        )
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(out), str(source)],
        check=True, capture_output=True, cwd=out,
    )  # fmt: skip
    (path,) = out.glob("svdag-*.whl")
    return path


def _package_dirs(root: Path) -> set[str]:
    return {
        str(init.parent.relative_to(root)).replace("/", ".") for init in root.rglob("__init__.py")
    }


def test_the_wheel_holds_every_package_and_kernel(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    packages = {name.rsplit("/", 1)[0].replace("/", ".") for name in names if "__init__" in name}
    source = set().union(*(_package_dirs(REPO / top) for top in ("client", "opencl", "service")))
    assert source <= packages, f"missing from the wheel: {sorted(source - packages)}"
    kernels = {p.name for p in (REPO / "opencl").rglob("*.cl")}
    assert kernels
    assert kernels <= {Path(n).name for n in names if n.endswith(".cl")}
    static = REPO / "service" / "svdag_service" / "web" / "static"
    pages = {f"svdag_service/web/static/{p.name}" for p in static.iterdir() if p.is_file()}
    assert {"svdag_service/web/static/index.html", "svdag_service/web/static/viewer.js"} <= pages
    assert pages <= set(names), f"missing from the wheel: {sorted(pages - set(names))}"


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory: pytest.TempPathFactory, wheel: Path) -> Path:
    venv = tmp_path_factory.mktemp("venv") / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    ours = sysconfig.get_paths()
    deps = {ours["purelib"], ours["platlib"]}
    (Path(purelib) / "svdag-test-deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q",
         str(wheel)],
        check=True, capture_output=True,
    )  # fmt: skip
    return venv


def test_installed_wheel_serves_a_build(fresh_venv: Path, tmp_path: Path) -> None:
    python = fresh_venv / "bin" / "python"
    where = subprocess.run(
        [str(python), "-c", "import svdag, svdag_service.api; print(svdag.__file__)"],
        check=True, capture_output=True, text=True, cwd=tmp_path,
    ).stdout  # fmt: skip
    assert where.startswith(str(fresh_venv)), where
    svc = Service(tmp_path / "data", program=[str(fresh_venv / "bin" / "svdag")])
    try:
        svc.start_api(workers=1)
        r = svc.upload((MESHES / "suzanne.obj").read_bytes(), "suzanne.obj", depth=5)
        assert r.status_code == 202, r.text
        job = svc.wait_job(r.json()["id"])
        assert job["status"] == "done", job
        dag = svc.http.get(f"/dag/{job['id']}")
        assert dag.status_code == 200
        svdag_format.to_nodes(svdag_format.decode(dag.content))
    finally:
        svc.close()
