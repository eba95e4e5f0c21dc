"""Answers and failed requests to exceptions (:mod:`svdag.exceptions`).

A transport failure of httpx becomes a :class:`~svdag.TransportError` (a
:class:`~svdag.Timeout` when no answer came in time); an error answer becomes an
:class:`~svdag.APIError` holding its problem+json fields, :class:`~svdag.NotFound`
for 404 and :class:`~svdag.BuildFailed` for a 422 that says the build failed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import httpx

from svdag.exceptions import APIError, BuildFailed, NotFound, Timeout, TransportError

if TYPE_CHECKING:
    from svdag._calls import Call


def transport_error(exc: httpx.HTTPError, request: Call) -> TransportError:
    """The :class:`TransportError` (or :class:`Timeout`) of a request httpx could not send."""
    where = f"{request.method} {request.path}"
    err: TransportError
    if isinstance(exc, httpx.TimeoutException):
        err = Timeout(f"{where}: no answer in time ({type(exc).__name__})")
    else:
        err = TransportError(f"{where}: {str(exc) or type(exc).__name__}")
    err.__cause__ = exc
    return err


def problem(response: httpx.Response) -> dict[str, Any]:
    """The answer's JSON object (a problem+json body), or ``{}`` when it holds none."""
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def raise_for_status(response: httpx.Response, *, build_failed_on_422: bool = False) -> None:
    """Raise the :class:`APIError` an error answer stands for (nothing for 1xx-3xx)."""
    status = response.status_code
    if status < 400:
        return
    body = problem(response)
    title = str(body.get("title") or response.reason_phrase or f"HTTP {status}")
    detail = body.get("detail")
    if detail is None and not body:
        detail = response.text[:500] or None
    kind = str(body.get("type") or "about:blank")
    cls: type[APIError] = APIError
    if status == 404:
        cls = NotFound
    elif status == 422 and build_failed_on_422:
        cls = BuildFailed
        detail = body.get("error") or detail
    raise cls(status, title, None if detail is None else str(detail), type=kind, body=body)


def raise_for_dag_status(response: httpx.Response, path: str) -> None:
    """The checks of a ``GET /dag/{id}`` answer: an error (422: the build failed), or
    anything but 200 (a 304 is dealt with before)."""
    raise_for_status(response, build_failed_on_422=True)
    if response.status_code != 200:
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"GET {path} answered {response.status_code}, not 200",
        )


def json_object(response: httpx.Response, *, build_failed_on_422: bool = False) -> dict[str, Any]:
    """The JSON object of a successful answer; raises for an error or any other body."""
    raise_for_status(response, build_failed_on_422=build_failed_on_422)
    try:
        body = response.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        raise APIError(
            response.status_code,
            "Unexpected answer",
            f"{response.request.method} {response.request.url.path} did not answer a JSON object",
        )
    return body


def build_failed_answer(response: httpx.Response) -> bool:
    """Whether a 422 says the DAG's build failed (not that the request was bad)."""
    return response.status_code == 422 and problem(response).get("job_status") == "failed"


def build_failed(job: Mapping[str, Any]) -> BuildFailed:
    """The :class:`BuildFailed` of a job object whose status is ``failed``."""
    return BuildFailed(
        422,
        "Build failed",
        str(job.get("error") or "the build failed"),
        body=dict(job),
    )
