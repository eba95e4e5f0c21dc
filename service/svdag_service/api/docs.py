"""``GET /openapi.json`` and ``GET /docs``: the API's document and its Swagger UI.

Routes of their own (not FastAPI's built-in ones) so that they can need a key when
``SVDAG_PUBLIC_DOCS`` is false.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse

router = APIRouter(tags=["docs"], include_in_schema=False)


@router.get("/openapi.json")
async def openapi_document(request: Request) -> JSONResponse:
    doc: dict[str, Any] = request.app.openapi()
    return JSONResponse(doc)


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(openapi_url="/openapi.json", title="svdag API")
