"""The build's time limit follows its depth, and the OpenAPI document declares it (and
is well formed: one operation id per operation)."""

from __future__ import annotations

from pathlib import Path

import pytest

from svdag_service.api import create_app
from svdag_service.settings import Settings


def test_limit_grows_above_the_base_depth(tmp_path: Path) -> None:
    s = Settings(data=tmp_path)
    assert s.job_time_limit(11) == (1800.0, "SVDAG_JOB_TIMEOUT_BASE, for depths up to 15")
    assert s.job_time_limit(15)[0] == 1800.0
    assert s.job_time_limit(16)[0] == 5400.0
    limit, reason = s.job_time_limit(17)
    assert limit == 16200.0
    assert "depth 17" in reason
    assert "SVDAG_JOB_TIMEOUT_GROWTH 3" in reason


def test_one_fixed_limit_overrides_the_depths(tmp_path: Path) -> None:
    s = Settings(data=tmp_path, job_timeout=60)
    assert s.job_time_limit(5) == s.job_time_limit(17) == (60.0, "SVDAG_JOB_TIMEOUT")


def test_the_limits_read_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SVDAG_JOB_TIMEOUT_BASE", "100")
    monkeypatch.setenv("SVDAG_JOB_TIMEOUT_GROWTH", "2")
    monkeypatch.setenv("SVDAG_JOB_TIMEOUT_FROM_DEPTH", "10")
    s = Settings(data=tmp_path)
    assert s.job_time_limit(12)[0] == 400.0
    assert Settings.model_validate(s.model_dump()).job_time_limit(12)[0] == 400.0
    env = s.to_env()
    assert "SVDAG_JOB_TIMEOUT" not in env  # unset travels as unset, not as "None"
    assert env["SVDAG_JOB_TIMEOUT_GROWTH"] == "2.0"


def test_openapi_declares_the_limit_of_every_depth(tmp_path: Path) -> None:
    s = Settings(data=tmp_path, min_depth=4, max_depth=17)
    doc = create_app(s).openapi()
    limits = doc["paths"]["/build"]["post"]["x-limits"]["job_time_limit_seconds"]
    assert list(limits) == [str(d) for d in range(4, 18)]
    assert limits["4"] == 1800.0
    assert limits["17"] == 16200.0


def test_openapi_has_one_operation_id_per_operation(tmp_path: Path) -> None:
    """Every method of every path has its own operation id (client generators key on it),
    and building the document warns about nothing (FastAPI warns on duplicate ids)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        doc = create_app(Settings(data=tmp_path)).openapi()
    ids = [op["operationId"] for path in doc["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids))
    assert set(doc["paths"]["/dag/{dag_id}"]) >= {"get", "head"}
