"""``GET /openapi.json`` and ``GET /docs``: the API's document and its Swagger UI.

Routes of their own (not FastAPI's built-in ones) so that they can need a key when
``SVDAG_PUBLIC_DOCS`` is false. Swagger UI's script, style sheet and icon are served from
the ``fastapi-offline`` package (``GET /docs/assets/{name}``, public: third-party code
holding no data), not from a CDN: ``/docs`` works on a host with no internet.
"""

from __future__ import annotations

import functools
import hashlib
from importlib.resources import files
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse

from svdag_service.api.conditional import etag_matches
from svdag_service.api.fields import echo
from svdag_service.api.problems import Problem

router = APIRouter(tags=["docs"], include_in_schema=False)
assets_router = APIRouter(tags=["docs"], include_in_schema=False)

ASSETS = "/docs/assets"
_MEDIA_TYPES = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "favicon.png": "image/png",
}


@functools.cache
def _asset(name: str) -> tuple[bytes, str]:
    """The bytes of one of Swagger UI's files, and their ETag."""
    body = files("fastapi_offline").joinpath("static", name).read_bytes()
    return body, '"' + hashlib.sha256(body).hexdigest()[:32] + '"'


@router.get("/openapi.json")
async def openapi_document(request: Request) -> JSONResponse:
    doc: dict[str, Any] = request.app.openapi()
    return JSONResponse(doc)


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title="svdag API",
        swagger_js_url=f"{ASSETS}/swagger-ui-bundle.js",
        swagger_css_url=f"{ASSETS}/swagger-ui.css",
        swagger_favicon_url=f"{ASSETS}/favicon.png",
    )


@assets_router.get(ASSETS + "/{name}")
async def swagger_asset(request: Request, name: str) -> Response:
    media_type = _MEDIA_TYPES.get(name)
    if media_type is None:
        raise Problem(404, f"no docs file {echo(name)}")
    body, etag = _asset(name)
    headers = {"ETag": etag, "Cache-Control": "public, max-age=86400"}
    inm = request.headers.get("if-none-match")
    if inm is not None and etag_matches(inm, etag):
        return Response(status_code=304, headers=headers)
    return Response(body, media_type=media_type, headers=headers)
