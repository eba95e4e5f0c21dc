"""Errors as ``application/problem+json`` (RFC 9457), and their place in the OpenAPI document.

Routes raise :class:`Problem`; FastAPI's own errors (validation, unknown routes) and
unexpected exceptions are turned into the same shape. :func:`problem_responses`
declares error codes on a route; the OpenAPI document serves every 4xx/5xx as
the problem media type (:mod:`svdag_service.api.openapi`).
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from svdag_service.operations.errors import (
    Conflict,
    NotAllowed,
    NotFound,
    OperationError,
    QuotaExceeded,
    TooManyJobs,
)
from svdag_service.storage.disk import is_full, is_read_only

PROBLEM_TYPE = "application/problem+json"
PATH_CHARS = 100
log = logging.getLogger("svdag.api")


class ProblemDetails(BaseModel):
    """An error: ``title`` names the kind, ``detail`` says what to do; extra members allowed."""

    model_config = ConfigDict(extra="allow")

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None


class Problem(Exception):
    """An error answer. ``extra`` members are added to the problem object."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.title = title or HTTPStatus(status).phrase
        self.headers = headers or {}
        self.extra = extra


def problem_response(
    request: Request | None,
    status: int,
    detail: str,
    *,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": title or HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = _path(request)
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_TYPE)


def _path(request: Request) -> str:
    """The request's path for an answer, cut to :data:`PATH_CHARS` (an id of 10 kB is not
    sent back whole)."""
    path = request.url.path
    return path if len(path) <= PATH_CHARS else path[:PATH_CHARS] + "…"


async def _on_problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, Problem)
    return problem_response(
        request, exc.status, exc.detail, title=exc.title, headers=exc.headers, **exc.extra
    )


def _where(loc: tuple[Any, ...] | list[Any]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or "request"


async def _on_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"field": _where(e.get("loc", ())), "message": e.get("msg", "")} for e in exc.errors()
    ]
    detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors) or "invalid request"
    return problem_response(request, 422, detail, title="Invalid request", errors=errors)


async def _on_http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).description
    if exc.status_code == 404:
        detail = f"no route {request.method[:16]} {_path(request)}; see /docs for the API"
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        allowed = _allowed_methods(request)
        headers["Allow"] = ", ".join(allowed)
        detail = f"{request.method[:16]} is not allowed on this path; it takes {', '.join(allowed)}"
    return problem_response(request, exc.status_code, detail, headers=headers)


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route takes on the request's path (the ``Allow`` of a 405)."""
    methods: set[str] = set()
    for route in request.app.routes:
        match, _ = route.matches(request.scope)
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def storage_problem(exc: OSError, doing: str) -> Problem:
    """The answer to a failed write of the data directory (no path in it): 507 when the
    disk is full, 503 when it may not be written or fails otherwise."""
    if is_full(exc):
        return Problem(
            507,
            f"the service has no disk space left {doing}; try again later",
            headers={"Retry-After": "60"},
        )
    if is_read_only(exc):
        return Problem(503, f"the service cannot write its data {doing}; tell its operator")
    return Problem(503, f"the service could not write its data {doing} ({exc.strerror})")


async def _on_os_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, OSError)
    log.warning("%s %s: %s", request.method, request.url.path, exc)
    problem = storage_problem(exc, "for this request")
    return await _on_problem(request, problem)


_OPERATION_STATUS: dict[type[OperationError], tuple[int, str, dict[str, str]]] = {
    NotFound: (404, "Not Found", {}),
    NotAllowed: (403, "Forbidden", {}),
    Conflict: (409, "Conflict", {}),
    TooManyJobs: (429, "Too many jobs", {"Retry-After": "30"}),
    QuotaExceeded: (403, "Quota exceeded", {}),
}


async def _on_operation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, OperationError)
    status, title, headers = _OPERATION_STATUS.get(type(exc), (409, "Conflict", {}))
    return problem_response(request, status, str(exc), title=title, headers=headers)


async def _on_disconnect(request: Request, exc: Exception) -> JSONResponse:
    """The client went away mid-request: one log line; the answer goes nowhere."""
    log.info("client %s disconnected during %s %s", _client(request), request.method,
             request.url.path)  # fmt: skip
    return problem_response(request, 400, "the client disconnected before the request ended")


def _client(request: Request) -> str:
    return request.client.host if request.client else "unknown"


async def _on_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return problem_response(
        request,
        500,
        f"the server failed unexpectedly ({type(exc).__name__}); the error is in its log",
    )


def install_problem_handlers(app: FastAPI) -> None:
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(ClientDisconnect, _on_disconnect)
    app.add_exception_handler(OSError, _on_os_error)
    app.add_exception_handler(OperationError, _on_operation_error)
    app.add_exception_handler(Exception, _on_error)


def problem_responses(*codes: int, **descriptions: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for error codes (``descriptions`` keyed ``e404=...``)."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        out[code] = {
            "model": ProblemDetails,
            "description": descriptions.get(f"e{code}", HTTPStatus(code).phrase),
        }
    return out
