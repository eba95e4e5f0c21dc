"""``svdag serve`` (the API, with N worker processes) and ``svdag worker`` (one worker)."""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from svdag_service.settings import Settings

log = logging.getLogger("svdag.serve")


def _settings(args: argparse.Namespace) -> Settings:
    """The settings of the environment with the command's options over them."""
    from svdag_service.settings import Settings

    settings = Settings().with_overrides(
        data=getattr(args, "data", None),
        host=getattr(args, "host", None),
        port=getattr(args, "port", None),
        workers=getattr(args, "workers", None),
        api_processes=getattr(args, "api_processes", None),
    )
    return settings.with_overrides(data=settings.data.resolve())


class WorkerPool:
    """``n`` ``svdag worker`` processes, each restarted when it dies."""

    def __init__(self, n: int, env: dict[str, str]) -> None:
        self.n = n
        self.env = env
        self.procs: list[subprocess.Popen[bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="svdag-pool", daemon=True)

    def _spawn(self) -> subprocess.Popen[bytes]:
        return subprocess.Popen([sys.executable, "-m", "svdag.cli", "worker"], env=self.env)

    def start(self) -> None:
        self.procs = [self._spawn() for _ in range(self.n)]
        self._thread.start()

    def _watch(self) -> None:
        while not self._stop.wait(1.0):
            for i, proc in enumerate(self.procs):
                code = proc.poll()
                if code is not None and not self._stop.is_set():
                    log.warning("worker pid %d exited (%s); starting another", proc.pid, code)
                    self.procs[i] = self._spawn()

    def stop(self, grace: float = 10.0) -> None:
        self._stop.set()
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for proc in self.procs:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def run_serve(args: argparse.Namespace) -> int:
    """``svdag serve``: the API and ``settings.workers`` worker processes until a signal."""
    settings = _settings(args)
    refusal = _refusal(settings, bool(getattr(args, "no_auth", False)))
    if refusal is not None:
        print(f"svdag serve: {refusal}", file=sys.stderr)
        return 2
    settings.prepare()
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s"
    )
    pool = WorkerPool(settings.workers, {**os.environ, **settings.to_env()})
    _exit_on_signals()
    pool.start()
    try:
        _run_api(settings)
    finally:
        pool.stop()
    return 0


def _refusal(settings: Settings, no_auth: bool) -> str | None:
    """Why the API must not start (an open API on a reachable address), or ``None``."""
    from svdag_service.access.exposure import refusal
    from svdag_service.access.keys import KeyFile, KeyFileError

    try:
        configured = KeyFile(settings.keys_path).configured()
    except KeyFileError as exc:
        return str(exc)
    return refusal(settings.host, configured, no_auth)


def _exit_on_signals() -> None:
    """SIGTERM and SIGINT raise ``SystemExit(0)``: uvicorn re-raises the signal it stopped
    on under the handlers it found, these, and the worker pool is stopped on the way out."""

    def stop(signum: int, frame: Any) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)


def _run_api(settings: Settings) -> None:
    """Serve the API in this process, or in ``settings.api_processes`` uvicorn workers."""
    import uvicorn

    from svdag_service.api import create_app
    from svdag_service.api.server import uvicorn_options

    options = uvicorn_options(settings)
    if settings.api_processes <= 1:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, **options)
        return
    os.environ.update(settings.to_env())  # the uvicorn workers' create_app reads them
    metrics_dir: str | None = None
    if "PROMETHEUS_MULTIPROC_DIR" not in os.environ:
        # One /metrics scrape sums the processes behind this port (svdag_service.metrics).
        metrics_dir = tempfile.mkdtemp(prefix="svdag-metrics-")
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = metrics_dir
    try:
        uvicorn.run(
            "svdag_service.api:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.api_processes,
            **options,
        )
    finally:
        if metrics_dir is not None:
            shutil.rmtree(metrics_dir, ignore_errors=True)


def run_worker_command(args: argparse.Namespace) -> int:
    from svdag_service.worker.worker import run_worker

    return run_worker(_settings(args))


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``serve`` and ``worker`` to the ``svdag`` command."""
    serve = subparsers.add_parser(
        "serve",
        help="run the HTTP API with worker processes",
        description="Run the API (uvicorn) and N build workers on one data directory. "
        "Every option is also an SVDAG_* environment variable.",
    )
    serve.add_argument("--host", help="listen address (SVDAG_HOST, default 127.0.0.1)")
    serve.add_argument("--port", type=int, help="listen port (SVDAG_PORT, default 8000)")
    serve.add_argument("--data", help="data directory (SVDAG_DATA, default ./data)")
    serve.add_argument(
        "--workers",
        type=int,
        help="worker processes; 0 for the API alone (SVDAG_WORKERS, default 1)",
    )
    serve.add_argument(
        "--api-processes", type=int, help="uvicorn processes (SVDAG_API_PROCESSES, default 1)"
    )
    serve.add_argument(
        "--no-auth",
        action="store_true",
        help="start on a non-loopback host without API keys (anyone who reaches it may "
        "build and read); keys in the key file are checked all the same",
    )
    serve.set_defaults(func=run_serve)
    worker = subparsers.add_parser(
        "worker",
        help="run one build worker",
        description="Take build jobs from the queue of a data directory and build them.",
    )
    worker.add_argument("--data", help="data directory (SVDAG_DATA, default ./data)")
    worker.set_defaults(func=run_worker_command)
