"""The OpenCL context, queue and compiled programs of this process.

Kernels live in ``opencl/svdag_opencl/*.cl``, with the headers they share (``*.h``)
beside them. A program's source is its ``.cl`` file with every local include
(``#include "x.h"``) resolved here, on the host, into one text
(:func:`kernel_source`): PoCL's and pyopencl's caches of compiled programs key on
that text, so a changed header always means a new source. A program is built once
per process and context; pyopencl keeps the compiled binaries in its on-disk cache
(and PoCL in its own), so a new process does not pay the compile again. The device
is PoCL's CPU device unless the process chose another platform with
:func:`configure` (its settings' ``opencl_platform``, ``SVDAG_OPENCL_PLATFORM``).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.resources import files
from importlib.resources.abc import Traversable
from typing import Any

import pyopencl as cl

from svdag_opencl.constants import define_options


class OpenCLUnavailable(RuntimeError):
    """No usable OpenCL device."""


class KernelSourceError(ValueError):
    """A kernel file, or a header it includes, is missing or names a header badly."""


# A local include on a line of its own: #include "name.h" (a trailing // comment allowed).
_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]*"([^"]*)"[ \t]*(//.*)?$')
_HEADER_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")  # a file of the folder itself


def kernel_source(name: str, folder: Traversable | None = None) -> str:
    """The source of the program ``name``: ``<name>.cl`` of ``folder`` (by default this
    package's folder) with its local includes resolved (see :func:`resolve_includes`)."""
    return resolve_includes(f"{name}.cl", files("svdag_opencl") if folder is None else folder)


def resolve_includes(filename: str, folder: Traversable) -> str:
    """The text of ``folder/filename`` with each ``#include "x.h"`` line replaced by the
    text of ``folder/x.h`` (resolved in turn), each file once: a file already included
    (or the one being read) gives an empty line. Other lines, ``#include <...>``
    included, are kept. ``#line`` markers keep the compiler's messages pointing at the
    right file and line. Includes are resolved wherever they are written, so they belong
    at the top level of a file, outside any ``#if``.

    Raises:
        KernelSourceError: a file is missing, or an include names something other than a
            file of ``folder`` (a path, an empty name).
    """
    return f'#line 1 "{filename}"\n' + _expand(filename, folder, {filename})


def _expand(filename: str, folder: Traversable, seen: set[str]) -> str:
    path = folder / filename
    if not path.is_file():
        raise KernelSourceError(f"no kernel file {filename!r} in {folder}")
    out: list[str] = []
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    for number, line in enumerate(lines, start=1):
        match = _INCLUDE.match(line.rstrip("\r\n"))
        if match is None:
            out.append(line)
            continue
        header = match.group(1)
        where = f'{filename}:{number}: #include "{header}"'
        if not _HEADER_NAME.fullmatch(header):
            raise KernelSourceError(f"{where}: not the name of a file of {folder}")
        if not (folder / header).is_file():
            raise KernelSourceError(f"{where}: no such file in {folder}")
        if header in seen:
            out.append("\n")  # (the line stays, so the line numbers do)
            continue
        seen.add(header)
        text = _expand(header, folder, seen)
        out.append(f'#line 1 "{header}"\n{text}')
        if not text.endswith("\n"):
            out.append("\n")
        out.append(f'#line {number + 1} "{filename}"\n')
    return "".join(out)


@dataclass
class Device:
    """An OpenCL context on one device, its queue, and the programs built for it."""

    context: Any
    queue: Any
    device: Any
    _programs: dict[tuple[str, tuple[str, ...]], Any] = field(default_factory=dict)
    _kernels: dict[tuple[str, str, tuple[str, ...]], Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def description(self) -> dict[str, str]:
        """``{"platform", "device", "version"}`` of this device, for the stats."""
        return {
            "platform": str(self.device.platform.name).strip(),
            "device": str(self.device.name).strip(),
            "version": str(self.device.version).strip(),
        }

    @property
    def host_memory(self) -> bool:
        """True when buffers live in this process's memory (a CPU device, as PoCL's):
        a buffer's pages are committed only as they are first written, and mapping it
        gives the host the same memory without a copy."""
        return bool(self.device.type & cl.device_type.CPU)

    @property
    def max_alloc_bytes(self) -> int:
        """The largest buffer the device allows, in bytes."""
        return int(self.device.max_mem_alloc_size)

    def fork(self) -> Device:
        """The same device and context with a queue of its own (and kernel objects of its
        own), for another thread: commands on the two queues may run side by side."""
        return Device(
            context=self.context,
            queue=cl.CommandQueue(self.context),
            device=self.device,
            _programs=self._programs,
            _lock=self._lock,
        )

    def program(self, name: str, options: tuple[str, ...] = ()) -> Any:
        """The built program of ``opencl/svdag_opencl/<name>.cl`` with the constants'
        ``-D`` options (:func:`svdag_opencl.constants.define_options`) and ``options``
        (cached by ``(name, options)``)."""
        key = (name, options)
        with self._lock:
            prog = self._programs.get(key)
            if prog is None:
                source = kernel_source(name)
                prog = cl.Program(self.context, source).build(options=[*define_options(), *options])
                self._programs[key] = prog
            return prog

    def kernel(self, program: str, name: str, options: tuple[str, ...] = ()) -> Any:
        """The kernel ``name`` of :meth:`program` (one instance per process: not thread-safe
        to enqueue from several threads at once)."""
        key = (program, name, options)
        kern = self._kernels.get(key)
        if kern is None:
            kern = cl.Kernel(self.program(program, options), name)
            self._kernels[key] = kern
        return kern


DEFAULT_PLATFORM = "Portable Computing Language"  # PoCL, its CPU device
_platform = DEFAULT_PLATFORM
_platform_lock = threading.Lock()


def configure(platform: str) -> None:
    """Choose the OpenCL platform that :func:`get_context` opens: (a part of) its name, any
    case (the first platform with a device when none matches). Each process calls it at
    its start with its settings' ``opencl_platform``; a process that does not traces and
    builds on :data:`DEFAULT_PLATFORM`.

    Raises:
        RuntimeError: this process's context is already open on another platform's choice.
    """
    global _platform
    with _platform_lock:
        if platform != _platform and get_context.cache_info().currsize:
            raise RuntimeError(
                f"OpenCL is already open on {_platform!r}: configure {platform!r} before it"
            )
        _platform = platform


def _pick_device(wanted: str) -> Any:
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise OpenCLUnavailable(f"no OpenCL platform: {exc}") from None
    ordered = sorted(platforms, key=lambda p: wanted.lower() not in p.name.lower())
    for platform in ordered:
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        if devices:
            return devices[0]
    raise OpenCLUnavailable("no OpenCL device found (is pyopencl[pocl] installed?)")


@lru_cache(maxsize=1)
def get_context() -> Device:
    """This process's :class:`Device` (created on first use, on the platform that
    :func:`configure` chose)."""
    with _platform_lock:
        wanted = _platform
    device = _pick_device(wanted)
    context = cl.Context([device])
    return Device(context=context, queue=cl.CommandQueue(context), device=device)
