"""The worker's side of its builder child: start it, run one build in it, stop it.

:class:`Builder` owns the child process (:func:`~svdag_service.worker.child.builder_main`)
and its pipe. A build ends in an :class:`Outcome`: ``done`` (the DAG's bytes and
statistics), ``error`` (the child could not build the mesh), ``crashed`` (the child died:
a signal, out of memory), ``timeout`` (killed at the time limit) or ``lost`` (the tick
refused: the job's lease is gone). The child is killed on ``crashed``, ``timeout`` and
``lost`` and started again by the next :meth:`Builder.run` or :meth:`Builder.start`.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from typing import Any, Literal, TypeAlias

from svdag_service.worker.child import builder_main
from svdag_service.worker.constants import CHILD_JOIN_SECONDS
from svdag_service.worker.keepalive import lease_kept
from svdag_service.worker.messages import BuildRequest, Done, Failed, FromChild, Progress, Ready

log = logging.getLogger("svdag.worker")

Tick: TypeAlias = Callable[[str, float], bool]
"""``tick(stage, progress) -> bool``: renew the lease; ``False`` once it is lost."""

LOST_MESSAGE = "the job's lease was taken over by another worker"


@dataclass
class Outcome:
    """How one build ended (see the module's text for the kinds)."""

    kind: Literal["done", "error", "crashed", "timeout", "lost"]
    message: str = ""
    data: bytes = b""
    stats: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Watch:
    """One build as the worker follows it: its clock and the child's last progress.

    Attributes:
        tick, tick_seconds: renew the lease every ``tick_seconds``.
        timeout: the build's time limit; ``deadline`` the monotonic time it ends at;
            ``limit_reason`` the setting it comes from, for the failure message.
        next_tick: monotonic time of the next ``tick``.
        stage, progress: what the child last reported.
    """

    tick: Tick
    tick_seconds: float
    timeout: float
    deadline: float
    next_tick: float
    stage: str = "load"
    progress: float = 0.0
    limit_reason: str = "SVDAG_JOB_TIMEOUT"


def _exit_text(code: int | None) -> str:
    if code is None:
        return "no exit status"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class Builder:
    """The worker's builder child process: started on demand, replaced when it dies."""

    def __init__(self, startup_timeout: float) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: BaseProcess | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._lifeline: multiprocessing.connection.Connection | None = None
        self.device: str | None = None
        self.startup_timeout = startup_timeout

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, tick: Tick | None = None, tick_seconds: float = 1.0) -> bool:
        """Start a fresh child and wait until its OpenCL programs are loaded.

        Args:
            tick: ``tick("start", 0.0) -> bool`` called every ``tick_seconds`` while the
                child starts (a worker holding a lease renews it there); ``False``
                abandons the start.

        Returns:
            ``True`` once the child is ready; ``False`` when ``tick`` abandoned it.

        Raises:
            RuntimeError: the child exited or did not get ready in ``startup_timeout``.
        """
        self.stop()
        proc, conn = self._spawn()
        if not self._wait_started(conn, tick, tick_seconds):
            return False
        try:
            message = conn.recv()
        except EOFError:
            proc.join(CHILD_JOIN_SECONDS)
            code = proc.exitcode
            self.stop()
            raise RuntimeError(
                f"the build process exited while starting ({_exit_text(code)})"
            ) from None
        if not isinstance(message, Ready):
            self.stop()
            raise RuntimeError(f"the build process sent {message!r} instead of getting ready")
        self.device = message.device
        log.info("builder pid %s ready on %s", proc.pid, self.device)
        return True

    def _spawn(self) -> tuple[BaseProcess, multiprocessing.connection.Connection]:
        """Start the child process; returns it and the worker's end of its pipe."""
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        life_read, life_write = self._ctx.Pipe(duplex=False)  # the child ends when it closes
        proc = self._ctx.Process(
            target=builder_main,
            args=(child_conn, life_read, os.getpid()),
            name="svdag-builder",
            daemon=True,
        )
        proc.start()
        child_conn.close()
        life_read.close()
        self._proc, self._conn, self._lifeline = proc, parent_conn, life_write
        return proc, parent_conn

    def _wait_started(
        self, conn: multiprocessing.connection.Connection, tick: Tick | None, tick_seconds: float
    ) -> bool:
        """Wait, ticking, until the starting child says something (or its pipe closes).

        Returns:
            ``False`` (the child stopped) when ``tick`` refused.

        Raises:
            RuntimeError: nothing came in ``startup_timeout`` (the child stopped).
        """
        deadline = time.monotonic() + self.startup_timeout
        while not conn.poll(max(0.0, min(tick_seconds, deadline - time.monotonic()))):
            if time.monotonic() >= deadline:
                self.stop()
                raise RuntimeError(
                    f"the build process did not start in {self.startup_timeout:.0f} s "
                    "(SVDAG_BUILDER_START_TIMEOUT)"
                )
            if tick is not None and not tick("start", 0.0):
                self.stop()
                return False
        return True

    def stop(self) -> None:
        """Kill the child (if any)."""
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join(CHILD_JOIN_SECONDS)
        for end in (self._conn, self._lifeline):
            if end is not None:
                end.close()
        self._proc = self._conn = self._lifeline = None

    def run(
        self,
        request: BuildRequest,
        timeout: float,
        tick: Tick,
        tick_seconds: float,
        limit_reason: str = "SVDAG_JOB_TIMEOUT",
    ) -> Outcome:
        """Build ``request`` in the child (started first if it is not running).

        Args:
            request: the build.
            timeout: seconds the build may take, counted once the child is ready;
                ``limit_reason`` says where that limit comes from (in the failure message).
            tick: ``tick(stage, progress) -> bool`` called every ``tick_seconds``, while
                a child starts too; returning ``False`` abandons the build (the lease
                was lost).
        """
        if not self.alive() and not self.start(tick, tick_seconds):
            return Outcome("lost", LOST_MESSAGE)
        assert self._conn is not None
        conn = self._conn
        conn.send(request)
        now = time.monotonic()
        watch = _Watch(tick, tick_seconds, timeout, now + timeout, now, limit_reason=limit_reason)
        while True:
            outcome = self._on_clock(watch)
            if outcome is not None:
                return outcome
            try:
                message = self._receive(conn, watch)
            except (EOFError, OSError):
                return self._crashed(watch)
            if message is not None:
                outcome = self._on_message(conn, message, watch)
                if outcome is not None:
                    return outcome

    def _on_clock(self, watch: _Watch) -> Outcome | None:
        """Tick when it is time; the outcome (child stopped) when the lease or the time
        limit ran out, else ``None``."""
        now = time.monotonic()
        if now >= watch.next_tick:
            if not watch.tick(watch.stage, watch.progress):
                self.stop()
                return Outcome("lost", LOST_MESSAGE)
            watch.next_tick = now + watch.tick_seconds
        if now >= watch.deadline:
            self.stop()
            return Outcome(
                "timeout",
                f"the build took longer than its time limit of {watch.timeout:g} s "
                f"({watch.limit_reason}) and was stopped; try a smaller depth",
            )
        return None

    @staticmethod
    def _receive(conn: multiprocessing.connection.Connection, watch: _Watch) -> FromChild | None:
        """The child's next message, waiting until the next tick or the deadline at most.

        Returns:
            ``None`` when nothing came in time.

        Raises:
            EOFError, OSError: the pipe broke (the child died).
        """
        wait = max(0.0, min(watch.next_tick, watch.deadline) - time.monotonic())
        if not conn.poll(wait):
            return None
        message: FromChild = conn.recv()
        return message

    def _on_message(
        self, conn: multiprocessing.connection.Connection, message: FromChild, watch: _Watch
    ) -> Outcome | None:
        """Follow one message of the child; the outcome once the build has ended."""
        if isinstance(message, Progress):
            watch.stage, watch.progress = message.stage, message.fraction
            return None
        if isinstance(message, Done):
            renew = functools.partial(watch.tick, "send", 1.0)
            try:
                with lease_kept(renew, watch.tick_seconds) as kept:
                    data = conn.recv_bytes()  # the DAG follows its stats
            except (EOFError, OSError):
                self.stop()
                return Outcome("crashed", "the build process died while sending the DAG")
            if kept.lost:
                return Outcome("lost", LOST_MESSAGE)
            return Outcome("done", data=data, stats=message.stats)
        if isinstance(message, Failed):
            return Outcome("error", message.message)
        return None

    def _crashed(self, watch: _Watch) -> Outcome:
        """The outcome of a child that died mid-build (stopped and reaped here)."""
        code = None
        if self._proc is not None:
            self._proc.join(CHILD_JOIN_SECONDS)
            code = self._proc.exitcode
        self.stop()
        return Outcome(
            "crashed",
            f"the build process crashed ({_exit_text(code)}) while building "
            f"(stage {watch.stage}, {watch.progress:.0%} done); the mesh may need more memory "
            "than the worker has: try a smaller depth",
        )
