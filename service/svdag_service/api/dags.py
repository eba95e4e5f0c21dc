"""``GET /dag/{id}`` (the file), ``GET /dag/{id}/stats`` and ``GET /dags`` (the list).

Hot DAGs are served from the process's :class:`~svdag_service.storage.store.DagCache`: an
open, memory-mapped file whose bytes go to the socket as memoryview slices, with no
database read and no copy in Python. Only a DAG not in the store costs a job-state
read, to say why (404 unknown, 409 not built yet, 422 failed).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from starlette.types import Receive, Scope, Send

from svdag_service.api.auth import Builder, Reader
from svdag_service.api.conditional import etag_matches, parse_range
from svdag_service.api.dag_lookup import not_stored
from svdag_service.api.deps import ServicesDep
from svdag_service.api.fields import echo, loose_query
from svdag_service.api.models import DagItem, DagList, DagStatsOut, JobLinks, iso
from svdag_service.api.problems import Problem, problem_responses
from svdag_service.jobs.state import BadCursor
from svdag_service.operations import removal
from svdag_service.storage.store import OpenDag

router = APIRouter(tags=["dags"])

CACHE_CONTROL = "public, max-age=31536000, immutable"
CHUNK = 4 * 1024 * 1024


class MappedResponse(Response):
    """Sends a slice of a mapped file in memoryview chunks, then calls ``on_close``."""

    def __init__(
        self,
        view: memoryview,
        status_code: int,
        headers: dict[str, str],
        on_close: Callable[[], None],
        on_sent: Callable[[int], None] | None = None,
    ) -> None:
        self.status_code = status_code
        self.background = None
        self._view = view
        self._on_close = on_close
        self._on_sent = on_sent
        self.raw_headers = [
            (k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()
        ]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await send(
                {
                    "type": "http.response.start",
                    "status": self.status_code,
                    "headers": self.raw_headers,
                }
            )
            view = self._view
            if scope.get("method") == "HEAD" or len(view) == 0:
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            for start in range(0, len(view), CHUNK):
                end = min(start + CHUNK, len(view))
                await send(
                    {
                        "type": "http.response.body",
                        "body": view[start:end],
                        "more_body": end < len(view),
                    }
                )
                if self._on_sent is not None:
                    self._on_sent(end - start)
        finally:
            self._on_close()


_DAG_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "description": "The .svdag file (FORMAT.md)",
    },
    206: {
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "description": "Part of the file, as asked with Range",
    },
    304: {"description": "Not modified: If-None-Match matched the ETag"},
    **problem_responses(
        404,
        409,
        416,
        422,
        e404="No such DAG (or evicted)",
        e409="Not built yet; the body has the job's status",
        e416="Range outside the file",
        e422="The build failed; the body has the error",
    ),
}


@router.get(
    "/dag/{dag_id}",
    summary="Download a DAG (.svdag)",
    response_class=Response,
    responses=_DAG_RESPONSES,
)
@router.head(  # a route of its own: one operation (and operation id) per method
    "/dag/{dag_id}",
    summary="A DAG download's headers (size, ETag, ranges) without its bytes",
    response_class=Response,
    responses=_DAG_RESPONSES,
)
async def get_dag(dag_id: str, request: Request, services: ServicesDep, caller: Reader) -> Response:
    cache = services.cache
    dag = cache.acquire(dag_id)
    if dag is None:
        raise await run_in_threadpool(not_stored, services, dag_id)
    released = False

    def release() -> None:
        nonlocal released
        if not released:
            released = True
            cache.release(dag)

    try:
        return _answer(dag, request, release, services.metrics.sent)
    except BaseException:
        release()
        raise


def _answer(
    dag: OpenDag,
    request: Request,
    release: Callable[[], None],
    on_sent: Callable[[int], None] | None = None,
) -> Response:
    stored = dag.stored
    headers = {
        "ETag": stored.etag,
        "Cache-Control": CACHE_CONTROL,
        "Accept-Ranges": "bytes",
    }
    inm = request.headers.get("if-none-match")
    if inm is not None and etag_matches(inm, stored.etag):
        release()
        return Response(status_code=304, headers=headers)
    headers["Content-Type"] = "application/octet-stream"
    headers["Content-Disposition"] = f'attachment; filename="{stored.id}.svdag"'
    size = stored.size
    wanted = request.headers.get("range")
    if_range = request.headers.get("if-range")
    if wanted is not None and (if_range is None or if_range.strip() == stored.etag):
        span = parse_range(wanted, size)
        if span is False:
            release()
            raise Problem(
                416,
                f"the range {echo(wanted)} is outside the file of {size} bytes",
                headers={"Content-Range": f"bytes */{size}"},
            )
        if span is not None:
            first, last = span
            headers["Content-Range"] = f"bytes {first}-{last}/{size}"
            headers["Content-Length"] = str(last - first + 1)
            return MappedResponse(dag.view[first : last + 1], 206, headers, release, on_sent)
    headers["Content-Length"] = str(size)
    return MappedResponse(dag.view, 200, headers, release, on_sent)


@router.get(
    "/dag/{dag_id}/stats",
    response_model=DagStatsOut,
    summary="A DAG's build statistics and its job's times",
    responses=problem_responses(
        404, 409, 422, e404="No such DAG", e409="Not built yet", e422="The build failed"
    ),
)
async def get_stats(dag_id: str, services: ServicesDep, caller: Reader) -> DagStatsOut:
    stored = services.cache.peek(dag_id)
    if stored is None:
        raise await run_in_threadpool(not_stored, services, dag_id)
    meta = stored.meta
    return DagStatsOut(
        id=stored.id,
        size=stored.size,
        etag=stored.etag,
        options=meta.get("options", {}),
        stats=meta.get("stats", {}),
        created_at=iso(meta.get("created_at")),
        started_at=iso(meta.get("started_at")),
        finished_at=iso(meta.get("finished_at")),
    )


@router.get(
    "/dags",
    response_model=DagList,
    summary="The stored DAGs, newest first (the caller's own; an admin's: all)",
    responses=problem_responses(422, e422="Bad limit or cursor"),
)
def list_dags(
    request: Request,
    services: ServicesDep,
    caller: Reader,
    limit: Annotated[int, Query(ge=1, le=1000, description="DAGs per page")] = 50,
    cursor: Annotated[
        str | None,
        Query(max_length=200, description="next_cursor of the previous page; empty: the first"),
    ] = None,
) -> DagList:
    loose = loose_query(request.query_params, ("limit",))
    if loose is not None:
        raise Problem(422, loose)
    owner = None if caller.is_admin else caller.owner
    try:
        jobs, next_cursor = services.state.list_done(limit, cursor or None, owner=owner)
    except BadCursor as exc:
        raise Problem(422, str(exc)) from None
    items = [
        DagItem(
            id=j.id,
            size=j.dag_bytes,
            etag=j.etag,
            options=j.options,
            filename=j.filename,
            created_at=iso(j.created_at),
            finished_at=iso(j.finished_at),
            links=JobLinks(job=f"/jobs/{j.id}", dag=f"/dag/{j.id}", stats=f"/dag/{j.id}/stats"),
        )
        for j in jobs
    ]
    return DagList(items=items, next_cursor=next_cursor)


@router.delete(
    "/dag/{dag_id}",
    status_code=204,
    response_class=Response,
    summary="Remove a stored DAG",
    description="An admin removes the DAG, its statistics and renders. An owner gives up "
    "their ownership: the DAG leaves the store with its last owner (other keys that built "
    "the same mesh keep it). Either way it leaves the caller's `GET /dags`.",
    responses=problem_responses(
        403,
        404,
        409,
        e403="The key does not own this DAG",
        e404="No stored DAG with this id",
        e409="The DAG is being downloaded or traced right now; retry",
    ),
)
async def delete_dag(dag_id: str, services: ServicesDep, caller: Builder) -> Response:
    await run_in_threadpool(removal.delete_dag, services, dag_id, caller.owner, caller.is_admin)
    services.cache.forget(dag_id)
    return Response(status_code=204)
