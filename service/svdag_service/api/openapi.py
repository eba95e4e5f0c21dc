"""The OpenAPI document: every error as problem+json, the limits the service enforces,
and API keys as they are configured now.

FastAPI writes the document from the routes; this module then
- serves every 4xx/5xx answer as ``application/problem+json`` (:class:`ProblemDetails`);
- declares the limits of *these* settings (depth range, render size and ao, ray and
  upload sizes, the ``/dags`` cursor), so that a client reading the document knows the
  answer before it asks;
- declares the bearer key required when the key file holds keys, optional when the API
  is open (with 401/403 on every operation that takes one).

A document is kept per mode (keys or open) and made again when the mode changes.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from svdag_service.api.exports import export_limits
from svdag_service.api.problems import PROBLEM_TYPE, ProblemDetails
from svdag_service.settings import Settings

_PROBLEM_REF = {"$ref": "#/components/schemas/ProblemDetails"}
_ACCESS_RESPONSES = {
    "401": "No API key, or an unknown one, while the service has keys",
    "403": "The API key lacks the scope this needs, or does not own the job or DAG",
}
CURSOR_PATTERN = r"^[A-Za-z0-9_-]{0,200}$"


def document(app: FastAPI, settings: Settings, keys_required: bool) -> dict[str, Any]:
    """The document for the current mode (cached in ``app.state``)."""
    cache: dict[bool, dict[str, Any]] = app.state.openapi_documents
    doc = cache.get(keys_required)
    if doc is None:
        doc = get_openapi(title=app.title, version=app.version, routes=app.routes)
        _problems(doc)
        _access(doc, keys_required)
        _limits(doc, settings)
        cache[keys_required] = doc
    return doc


def _operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (path, method, op)
        for path, item in doc.get("paths", {}).items()
        for method, op in item.items()
    ]


def _problems(doc: dict[str, Any]) -> None:
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas["ProblemDetails"] = ProblemDetails.model_json_schema()
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    for _, _, op in _operations(doc):
        responses = op.setdefault("responses", {})
        responses.setdefault("500", {"description": "Internal Server Error"})
        for code, answer in responses.items():
            if code[:1] in ("4", "5"):
                answer["content"] = {PROBLEM_TYPE: {"schema": _PROBLEM_REF}}


def _access(doc: dict[str, Any], keys_required: bool) -> None:
    for _, _, op in _operations(doc):
        security = op.get("security")
        if not security:
            continue
        if not keys_required:
            op["security"] = [{}, *security]  # open API: a key is optional
        responses = op["responses"]
        for code, description in _ACCESS_RESPONSES.items():
            responses.setdefault(
                code,
                {"description": description, "content": {PROBLEM_TYPE: {"schema": _PROBLEM_REF}}},
            )


def _parameter(op: dict[str, Any], name: str) -> dict[str, Any]:
    for param in op.get("parameters", []):
        if param.get("name") == name:
            schema: dict[str, Any] = param.setdefault("schema", {})
            return schema
    raise KeyError(name)


def _limits(doc: dict[str, Any], settings: Settings) -> None:
    paths = doc["paths"]
    render = paths["/dag/{dag_id}/render.png"]["get"]
    for name in ("width", "height"):
        _parameter(render, name)["maximum"] = settings.render_max_size
    _parameter(render, "ao")["maximum"] = settings.render_max_ao
    samples = _parameter(render, "samples")
    samples.pop("anyOf", None)
    samples.update(type="integer", minimum=1, maximum=settings.render_max_samples)
    cursor = _parameter(paths["/dags"]["get"], "cursor")
    cursor.pop("anyOf", None)
    cursor.update(type="string", pattern=CURSOR_PATTERN)
    form = paths["/build"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    depth = form["properties"]["depth"]
    depth.update(
        minimum=settings.min_depth, maximum=settings.max_depth, default=settings.default_depth
    )
    form["properties"]["mesh"]["maxLength"] = settings.max_upload_bytes
    paths["/build"]["post"]["x-limits"] = {
        "job_time_limit_seconds": {
            str(d): settings.job_time_limit(d)[0]
            for d in range(settings.min_depth, settings.max_depth + 1)
        }
    }
    paths["/build"]["post"]["x-limits"]["max_grid_voxels"] = settings.max_grid_voxels
    export = paths["/dag/{dag_id}/export/{format}"]["get"]
    export["x-limits"] = export_limits(settings)
    length = export["responses"]["200"]["headers"]["Content-Length"]["schema"]
    length["maximum"] = settings.export_max_bytes
    rays = paths["/dag/{dag_id}/rays"]["post"]["requestBody"]["content"]
    for name in ("origins", "directions"):
        rays["application/json"]["schema"]["properties"][name]["maxItems"] = settings.max_json_rays
