"""The public names of svdag, their shape, and what importing svdag pulls in."""

from __future__ import annotations

import inspect
import subprocess
import sys

import pytest

import svdag
from svdag import exceptions

PUBLIC = {
    "APIError",
    "AsyncClient",
    "AsyncJob",
    "BuildCancelled",
    "BuildFailed",
    "BuildTimeout",
    "Client",
    "DAG",
    "FormatError",
    "Grid",
    "Job",
    "NotFound",
    "SvdagError",
    "Timeout",
    "TransportError",
    "__version__",
    "open_remote",
}


def test_exported_names() -> None:
    assert set(svdag.__all__) == PUBLIC
    for name in PUBLIC:
        assert hasattr(svdag, name), name


def test_exception_tree_is_the_one_drawn() -> None:
    parents = {
        "SvdagError": Exception,
        "FormatError": svdag.SvdagError,
        "TransportError": svdag.SvdagError,
        "Timeout": svdag.TransportError,
        "BuildTimeout": svdag.SvdagError,
        "BuildCancelled": svdag.SvdagError,
        "APIError": svdag.SvdagError,
        "NotFound": svdag.APIError,
        "BuildFailed": svdag.APIError,
    }
    for name, parent in parents.items():
        cls = getattr(svdag, name)
        assert cls.__bases__[0] is parent, name
        assert name in (exceptions.__doc__ or ""), f"{name} is not in the drawn tree"
    assert not issubclass(svdag.BuildTimeout, svdag.TransportError)
    err = svdag.NotFound(404, "Not Found", "no such job", body={"status": 404})
    assert (err.status, err.title, err.detail, err.type) == (
        404,
        "Not Found",
        "no such job",
        "about:blank",
    )
    assert str(err) == "404 Not Found: no such job"


def _public_methods(cls: type) -> set[str]:
    return {n for n, v in vars(cls).items() if not n.startswith("_") and callable(v)}


def test_sync_and_async_have_the_same_methods() -> None:
    sync, aio = _public_methods(svdag.Client), _public_methods(svdag.AsyncClient)
    assert sync - {"close"} == aio - {"aclose"}
    assert {
        "build", "job", "dag", "download", "stats", "list", "raycast", "render", "cancel",
        "delete",
    } <= sync  # fmt: skip
    for name in aio - {"aclose"}:
        assert inspect.iscoroutinefunction(getattr(svdag.AsyncClient, name)), name
        s_params = list(inspect.signature(getattr(svdag.Client, name)).parameters)
        a_params = list(inspect.signature(getattr(svdag.AsyncClient, name)).parameters)
        assert s_params == a_params, name
    assert (
        _public_methods(svdag.Job)
        == _public_methods(svdag.AsyncJob)
        == {
            "refresh",
            "cancel",
            "wait",
            "download",
            "result",
        }
    )
    for name in ("refresh", "cancel", "wait", "result"):
        assert inspect.iscoroutinefunction(getattr(svdag.AsyncJob, name))
    assert hasattr(svdag.Client, "__enter__")
    assert hasattr(svdag.AsyncClient, "__aenter__")


def test_signatures() -> None:
    init = inspect.signature(svdag.Client.__init__).parameters
    assert init["base_url"].default == "http://127.0.0.1:8000"
    for name in ("timeout", "token", "transport"):
        assert init[name].kind is inspect.Parameter.KEYWORD_ONLY
    assert init["token"].default is None
    assert init["transport"].default is None
    build = inspect.signature(svdag.Client.build).parameters
    assert list(build) == [
        "self",
        "mesh",
        "depth",
        "bounds",
        "wait",
        "timeout",
        "progress",
        "colors",
        "color_error",
        "encoding",
    ]
    assert (build["depth"].default, build["bounds"].default) == (10, None)
    assert (build["wait"].default, build["timeout"].default, build["progress"].default) == (
        True,
        None,
        False,
    )
    assert build["wait"].kind is inspect.Parameter.KEYWORD_ONLY
    for name in (
        "load", "save", "contains", "raycast", "to_dense", "iter_voxels", "from_nodes", "colors"
    ):  # fmt: skip
        assert callable(getattr(svdag.DAG, name)), name
    for name in (
        "depth", "resolution", "voxels", "grid", "levels", "stats", "nbytes", "has_colors",
        "color_stream",
    ):  # fmt: skip
        assert isinstance(inspect.getattr_static(svdag.DAG, name), property), name
    ray = inspect.signature(svdag.DAG.raycast).parameters
    assert list(ray) == ["self", "origins", "directions", "t_max", "colors"]
    assert ray["colors"].kind is inspect.Parameter.KEYWORD_ONLY
    for cls in (svdag.Client, svdag.AsyncClient):
        remote = inspect.signature(cls.raycast).parameters
        assert list(remote) == ["self", "dag_id", "origins", "directions"]
        render = inspect.signature(cls.render).parameters
        names = ["width", "height", "azimuth", "elevation", "fov", "shadows", "ao", "samples"]
        names.append("framing")
        assert list(render) == ["self", "dag_id", *names]
        for name in names:
            assert render[name].kind is inspect.Parameter.KEYWORD_ONLY, name
            assert render[name].default is None, name  # the server's default


def test_import_needs_only_the_light_dependencies() -> None:
    code = (
        "import sys, svdag, svdag.client, svdag.dag, svdag.format, svdag.cli_client\n"
        "heavy = ['pyopencl', 'trimesh', 'fastapi', 'starlette', 'pydantic', 'uvicorn',"
        " 'svdag_service', 'scipy', 'huey']\n"
        "print(','.join(m for m in heavy if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == ""


def test_build_choices_form() -> None:
    from svdag._bodies import BuildChoices

    assert BuildChoices(9).form() == {"depth": "9"}
    assert BuildChoices(9, (0, 0, 0, 2), colors=True, color_error=4).form() == {
        "depth": "9",
        "bounds": "0.0,0.0,0.0,2.0",
        "colors": "true",
        "color_error": "4",
    }
    with pytest.raises(ValueError, match="color_error needs colors"):
        BuildChoices(9, color_error=4).form()
    assert BuildChoices(9, encoding="svdag").form() == {"depth": "9"}
    assert BuildChoices(9, encoding="ssvdag").form() == {"depth": "9", "encoding": "ssvdag"}
    with pytest.raises(ValueError, match="encoding must be"):
        BuildChoices(9, encoding="zip").form()
