"""Build jobs: :class:`Job` of a :class:`~svdag.Client`, :class:`AsyncJob` of an
:class:`~svdag.AsyncClient`, with the fields both read from ``GET /jobs/{id}``."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol, TypeVar

from svdag._calls import Flow
from svdag._errors import build_failed
from svdag._flows import Flows
from svdag.dag import DAG

T = TypeVar("T")


class Runner(Protocol):
    """What a :class:`Job` needs of its :class:`~svdag.Client`: its flows, and running one."""

    _flows: Flows

    def _run(self, flow: Flow[T]) -> T: ...


class AsyncRunner(Protocol):
    """What an :class:`AsyncJob` needs of its :class:`~svdag.AsyncClient`."""

    _flows: Flows

    async def _run(self, flow: Flow[T]) -> T: ...


def _time(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        return datetime.fromisoformat(value)
    except ValueError:
        return None


@dataclass
class JobFields:
    """What ``GET /jobs/{id}`` says about a build job."""

    id: str
    status: str = "queued"
    """``queued``, ``running``, ``done``, ``failed`` or ``cancelled``."""
    progress: float = 0.0
    """Fraction of the build done, 0..1."""
    stage: str = ""
    """What the build is doing (``queued``, ``load``, ``voxelize``, ...)."""
    error: str | None = None
    """Why the job failed; ``None`` unless failed."""
    created_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    data: dict[str, Any] = field(default_factory=dict)
    """The whole job object as the server sent it."""

    def _update(self, body: Mapping[str, Any]) -> None:
        self.id = str(body.get("id", self.id))
        self.status = str(body.get("status", self.status))
        self.progress = float(body.get("progress") or 0.0)
        self.stage = str(body.get("stage") or "")
        error = body.get("error")
        self.error = None if error is None else str(error)
        self.created_at = _time(body.get("created_at"))
        self.started_at = _time(body.get("started_at"))
        self.finished_at = _time(body.get("finished_at"))
        self.data = dict(body)

    @property
    def done(self) -> bool:
        """True once the job ended (``done``, ``failed`` or ``cancelled``)."""
        return self.status in ("done", "failed", "cancelled")

    def __repr__(self) -> str:
        return (
            f"<{type(self).__name__} {self.id} {self.status} "
            f"{self.progress:.0%}{' ' + self.stage if self.stage else ''}>"
        )


class Job(JobFields):
    """A build job of a :class:`Client`: ``id``, ``status``, ``progress``, ``stage``, ``error``."""

    def __init__(self, client: Runner, body: Mapping[str, Any]) -> None:
        super().__init__(id=str(body["id"]))
        self._client = client
        self._update(body)

    def refresh(self) -> Job:
        """Read the job's state from the server again; returns the job."""
        self._update(self._client._run(self._client._flows.job(self.id)))
        return self

    def cancel(self) -> Job:
        """Cancel the job on the server (see :meth:`Client.cancel`); returns the job."""
        self._update(self._client._run(self._client._flows.cancel(self.id)))
        return self

    def wait(self, timeout: float | None = None, progress: bool = False) -> DAG:
        """Poll (backing off) until the job ends; then download and return its DAG.

        Raises:
            BuildFailed: the job failed. BuildCancelled: it was cancelled.
            BuildTimeout: not ended within ``timeout`` seconds.
        """
        flows = self._client._flows
        then = flows.dag(self.id, progress)
        return self._client._run(
            flows.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    def download(
        self,
        path: str | os.PathLike[str],
        *,
        timeout: float | None = None,
        progress: bool = False,
    ) -> Path:
        """Poll until the job ends, then save its DAG file at ``path`` (streamed: never
        whole in memory; see :meth:`Client.download`).

        Raises:
            BuildFailed: the job failed. BuildTimeout: not ended within ``timeout`` seconds.
        """
        flows = self._client._flows
        then = flows.download(self.id, Path(path), progress)
        return self._client._run(
            flows.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    def result(self) -> DAG:
        """The DAG of the finished job, without waiting.

        Raises:
            BuildFailed: the job failed. APIError: (409) not finished yet.
        """
        if self.status == "failed":
            raise build_failed(self.data)
        return self._client._run(self._client._flows.dag(self.id))


class AsyncJob(JobFields):
    """A build job of an :class:`AsyncClient`; its methods are awaitable."""

    def __init__(self, client: AsyncRunner, body: Mapping[str, Any]) -> None:
        super().__init__(id=str(body["id"]))
        self._client = client
        self._update(body)

    async def refresh(self) -> AsyncJob:
        """Read the job's state from the server again; returns the job."""
        self._update(await self._client._run(self._client._flows.job(self.id)))
        return self

    async def cancel(self) -> AsyncJob:
        """Cancel the job on the server (see :meth:`Client.cancel`); returns the job."""
        self._update(await self._client._run(self._client._flows.cancel(self.id)))
        return self

    async def wait(self, timeout: float | None = None, progress: bool = False) -> DAG:
        """Poll until the job ends; then download and return its DAG (see :meth:`Job.wait`)."""
        flows = self._client._flows
        then = flows.dag(self.id, progress)
        return await self._client._run(
            flows.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    async def download(
        self,
        path: str | os.PathLike[str],
        *,
        timeout: float | None = None,
        progress: bool = False,
    ) -> Path:
        """Poll until the job ends, then save its DAG file (see :meth:`Job.download`)."""
        flows = self._client._flows
        then = flows.download(self.id, Path(path), progress)
        return await self._client._run(
            flows.wait_then(dict(self.data), timeout, progress, self._update, then)
        )

    async def result(self) -> DAG:
        """The DAG of the finished job, without waiting (see :meth:`Job.result`)."""
        if self.status == "failed":
            raise build_failed(self.data)
        return await self._client._run(self._client._flows.dag(self.id))
