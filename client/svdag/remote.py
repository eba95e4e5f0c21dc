"""A DAG read over HTTP ``Range`` requests: :func:`open_remote`.

:class:`RemoteDAG` answers the queries of :class:`svdag.DAG` (``contains``,
``raycast``, ``colors``, ``voxel_count``, ``to_dense``, ``iter_voxels``, ``header``,
``grid``, ...) on a stored DAG of the service without downloading it: its payload
words are read through a page cache (:class:`PageCache`) of ``GET /dag/{id}`` with
``Range: bytes=a-b``, so a query costs the pages its descent touches. The levels are
stored root first, so the top of the DAG, which every query crosses, is a few pages
read once; a point query then costs about one page per level.

Checks: the header's (docs/format.md, checks 1-16) when it opens, and every pointer
and mask a query reads (they must stay inside the payload's levels); not the CRC or
the structure scan, which would read the whole file. Colours need node numbers and
the counts: the first :meth:`RemoteDAG.colors` reads the whole payload once through
the cache (the structure checks 18-29 run on it) and the sections after it.

May import: numpy and the modules of :mod:`svdag`.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Callable
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from numpy.typing import NDArray

from svdag import _words as wq
from svdag import format as fmt
from svdag import sections
from svdag._calls import Call, Flow, request
from svdag._client import Client
from svdag._errors import raise_for_status
from svdag._reader import DagQueries
from svdag._scan import scan
from svdag.colors import ColorStream
from svdag.exceptions import APIError, FormatError
from svdag.grid import Grid

__all__ = ["PAGE_BYTES", "PageCache", "RemoteDAG", "open_remote"]

PAGE_BYTES = 1 << 16
"""Bytes per cached page (64 KiB)."""
MAX_PAGES = 1024
"""Pages the cache keeps (64 MiB), least recently used first out."""
_HEAD_BYTES = 1 << 16
_MAX_RUN_PAGES = 64  # pages per Range request at most (4 MiB)
_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+)")

Fetch = Callable[[int, int], bytes]
"""``fetch(first, stop)``: the file's bytes ``first .. stop - 1``."""


class PageCache:
    """The payload's words, read in pages of :data:`PAGE_BYTES` through ``fetch`` and kept
    in a least-recently-used cache of ``max_pages`` pages.

    Args:
        fetch: reads a byte range of the file.
        start: the payload's byte offset in the file.
        words: ``W``.
        page_bytes: a multiple of 8.
        max_pages: pages kept between reads (a read needing more holds them until it
            returns).
    """

    def __init__(
        self,
        fetch: Fetch,
        start: int,
        words: int,
        page_bytes: int = PAGE_BYTES,
        max_pages: int = MAX_PAGES,
    ) -> None:
        if page_bytes <= 0 or page_bytes % 8:
            raise ValueError(f"page_bytes must be a positive multiple of 8, not {page_bytes}")
        self._fetch, self._start, self._words = fetch, start, words
        self._page_words = page_bytes // 4
        self._max = max(1, max_pages)
        self._pages: OrderedDict[int, NDArray[np.uint32]] = OrderedDict()

    @property
    def size(self) -> int:
        return self._words

    def take(self, index: NDArray[np.int64]) -> NDArray[np.uint32]:
        """The words at ``index`` (any shape)."""
        flat = np.asarray(index, dtype=np.int64).reshape(-1)
        if flat.size == 0:
            return np.zeros(np.shape(index), dtype=np.uint32)
        if int(flat.min()) < 0 or int(flat.max()) >= self._words:
            raise FormatError("a pointer leaves the payload")
        page = flat // self._page_words
        wanted, where = np.unique(page, return_inverse=True)
        stacked = np.stack([self._page(int(p)) for p in self._load(wanted)])
        out: NDArray[np.uint32] = stacked[where.reshape(-1), flat - page * self._page_words]
        return out.reshape(np.shape(index))

    def read(self, start: int, stop: int) -> NDArray[np.uint32]:
        """Words ``start .. stop - 1``."""
        return self.take(np.arange(start, stop, dtype=np.int64))

    def _page(self, p: int) -> NDArray[np.uint32]:
        """Page ``p``, padded with zeros to a whole page."""
        words = self._pages[p]
        self._pages.move_to_end(p)
        if words.shape[0] == self._page_words:
            return words
        padded = np.zeros(self._page_words, dtype=np.uint32)
        padded[: words.shape[0]] = words
        return padded

    def _load(self, wanted: NDArray[np.int64]) -> NDArray[np.int64]:
        """Fetch the missing pages of ``wanted`` (runs of consecutive pages in one request
        each), then drop the least recently used beyond the bound; ``wanted``."""
        missing = [int(p) for p in wanted if int(p) not in self._pages]
        runs: list[list[int]] = []
        for p in missing:
            if runs and p == runs[-1][-1] + 1 and len(runs[-1]) < _MAX_RUN_PAGES:
                runs[-1].append(p)
            else:
                runs.append([p])
        for run in runs:
            self._fetch_run(run[0], run[-1] + 1)
        keep = set(wanted.tolist())
        while len(self._pages) > self._max:
            oldest = next(iter(self._pages))
            if oldest in keep:
                break
            self._pages.popitem(last=False)
        return wanted

    def _fetch_run(self, first: int, stop: int) -> None:
        lo = first * self._page_words
        hi = min(stop * self._page_words, self._words)
        data = self._fetch(self._start + 4 * lo, self._start + 4 * hi)
        if len(data) != 4 * (hi - lo):
            raise FormatError(f"the server sent {len(data)} bytes for {4 * (hi - lo)}")
        words = np.frombuffer(data, dtype="<u4").astype(np.uint32)
        for p in range(first, stop):
            a = (p - first) * self._page_words
            self._pages[p] = words[a : a + self._page_words]


class RemoteDAG(DagQueries):
    """A stored DAG of the service, queried through HTTP ranges (:func:`open_remote`).

    Attributes:
        bytes_transferred: body bytes received so far (header included).
        requests: Range requests sent so far.
    """

    def __init__(
        self,
        client: Client,
        dag_id: str,
        *,
        page_bytes: int = PAGE_BYTES,
        max_pages: int = MAX_PAGES,
        owns_client: bool = False,
    ) -> None:
        self._client, self._owns = client, owns_client
        self._path = client._flows._id_path("/dag", dag_id)
        self.dag_id = dag_id
        self.bytes_transferred = 0
        self.requests = 0
        self._size = -1
        head = self._fetch(0, _HEAD_BYTES)
        if len(head) >= 16 and 16 + int.from_bytes(head[8:16], "little") > len(head):
            want = 16 + int.from_bytes(head[8:16], "little")
            if want <= self._size:
                head = head + self._fetch(len(head), want)
        header, levels, start = fmt.decode_head(head, self._size)
        fmt.require_plain(header)  # pages of words are read in place: the plain layout only
        self._header, self._levels, self._start = header, levels, start
        self._grid = Grid.from_header(header)
        self._lay = wq.Layout(
            depth=int(header["depth"]),
            offsets=tuple(lv.offset for lv in levels),
            sizes=tuple(lv.words for lv in levels),
        )
        self._src = PageCache(
            self._fetch, start, int(header["payload_words"]), page_bytes, max_pages
        )
        self._compiled = False
        self._stream: ColorStream | None = None
        self._tables: tuple[list[wq.LevelStarts], list[NDArray[np.unsignedinteger[Any]]]] | None
        self._tables = None
        self._counts: list[NDArray[np.unsignedinteger[Any]]] = []

    # ------------------------------------------------------------------ HTTP

    def _fetch(self, first: int, stop: int) -> bytes:
        """Bytes ``first .. stop - 1`` of the file (fewer at its end)."""
        if self._size >= 0:
            stop = min(stop, self._size)
        if stop <= first:
            return b""
        data = self._client._run(self._range(first, stop))
        self.requests += 1
        self.bytes_transferred += len(data)
        return data

    def _range(self, first: int, stop: int) -> Flow[bytes]:
        headers = {"Range": f"bytes={first}-{stop - 1}"}
        response = yield from request(Call("GET", self._path, headers=headers))
        raise_for_status(response, build_failed_on_422=True)
        span = _CONTENT_RANGE.fullmatch(response.headers.get("content-range", ""))
        if response.status_code != 206 or span is None or int(span[1]) != first:
            raise APIError(
                response.status_code,
                "Unexpected answer",
                f"GET {self._path} with Range answered {response.status_code} without "
                "the range asked for",
            )
        self._size = int(span[3])
        return response.content

    # ------------------------------------------------------------------ colours

    def _color_stream(self) -> ColorStream | None:
        if self._stream is None and self.version == 2 and self._header.get("colors"):
            self._read_sections()
        return self._stream

    def _read_sections(self) -> None:
        """The sections after the payload, read whole: the counts and the stream."""
        end = self._start + 4 * self._src.size
        base = end - end % 8  # keeps the section area's alignment
        tail = memoryview(self._fetch(base, self._size))
        nodes = [lv.nodes for lv in self._levels]
        found = sections.read(self._header, tail, end - base, nodes)
        if found.colors is not None:
            self._stream = fmt.checked_stream(found.colors, self._header)
        if found.counts is not None:
            self._counts = found.counts

    def _color_tables(
        self,
    ) -> tuple[list[wq.LevelStarts], list[NDArray[np.unsignedinteger[Any]]]]:
        if self._tables is None:
            starts = scan(self._src, self._levels, self.depth)
            self._tables = (starts, self._counts)
        return self._tables

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Close the client (when :func:`open_remote` made it)."""
        if self._owns:
            self._client.close()

    def __enter__(self) -> RemoteDAG:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"<RemoteDAG {self.dag_id[:12]} depth={self.depth} voxels={self.voxels} "
            f"transferred={self.bytes_transferred}>"
        )


def open_remote(
    url_or_id: str,
    client: Client | None = None,
    *,
    page_bytes: int = PAGE_BYTES,
    max_pages: int = MAX_PAGES,
) -> RemoteDAG:
    """A stored DAG of the service, read through HTTP ``Range`` requests.

    Args:
        url_or_id: a DAG id (with ``client``), or the URL of ``GET /dag/{id}``
            (``http://host:8000/dag/ID``; without ``client`` one is made for its
            host, and closed by :meth:`RemoteDAG.close`).
        client: the :class:`svdag.Client` to send the requests with (its base URL, API
            key and timeouts).
        page_bytes: bytes per cached page (a multiple of 8).
        max_pages: pages the cache keeps.

    Raises:
        FormatError: the stored file's header is not valid, or it is not in the plain
            layout (an SSVDAG file: download it and read it with DAG.load).
        NotFound: no such DAG; APIError: the server's other errors.
    """
    owns = False
    dag_id = url_or_id
    if "://" in url_or_id:
        parts = urlsplit(url_or_id)
        prefix, _, dag_id = parts.path.rpartition("/dag/")
        if not dag_id or "/" in dag_id:
            raise ValueError(f"{url_or_id!r} is not the URL of a DAG (.../dag/ID)")
        if client is None:
            client, owns = Client(f"{parts.scheme}://{parts.netloc}{prefix}"), True
    elif client is None:
        client, owns = Client(), True
    try:
        return RemoteDAG(
            client, dag_id, page_bytes=page_bytes, max_pages=max_pages, owns_client=owns
        )
    except BaseException:
        if owns:
            client.close()
        raise
