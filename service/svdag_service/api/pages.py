"""``GET /`` (the dashboard), ``GET /view/{id}`` (the viewer) and ``GET /static/{name}``
(their files): the web pages of :mod:`svdag_service.web`.

The pages hold no data and need no key: their scripts call the API with the key a person
typed in (kept in the browser's storage), as any client does. Everything they load comes
from this service (a Content-Security-Policy of ``'self'`` says so to the browser), so they
work with no internet. Each file has a strong ETag of its content and is revalidated
(``Cache-Control: no-cache``): a new version of the service is seen at once.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from svdag_service.api.conditional import etag_matches
from svdag_service.api.fields import echo
from svdag_service.api.problems import Problem
from svdag_service.web import asset

router = APIRouter(tags=["pages"], include_in_schema=False)

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
PAGE_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}


def serve_file(request: Request, name: str) -> Response:
    """The static file ``name`` (304 when ``If-None-Match`` has its ETag; 404 unknown)."""
    found = asset(name)
    if found is None:
        raise Problem(404, f"no page file {echo(name)}")
    headers = {**PAGE_HEADERS, "ETag": found.etag}
    inm = request.headers.get("if-none-match")
    if inm is not None and etag_matches(inm, found.etag):
        return Response(status_code=304, headers=headers)
    return Response(found.body, media_type=found.media_type, headers=headers)


@router.get("/")
async def dashboard(request: Request) -> Response:
    return serve_file(request, "index.html")


@router.get("/view/{dag_id}")
async def viewer(request: Request, dag_id: str) -> Response:
    # The page reads the id from its address; an unknown one gets its error state there.
    return serve_file(request, "viewer.html")


@router.get("/static/{name}")
async def static_file(request: Request, name: str) -> Response:
    return serve_file(request, name)
