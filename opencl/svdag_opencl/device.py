"""The OpenCL context, queue and compiled programs of this process.

Kernels live in ``opencl/*.cl`` (installed as the package ``svdag_service.kernels``). A program
is built once per process and context; pyopencl keeps the compiled binaries in
its on-disk cache (and PoCL in its own), so a new process does not pay the
compile again. The device is PoCL's CPU device unless ``SVDAG_OPENCL_PLATFORM``
names (a part of) another platform's name.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.resources import files
from typing import Any

import pyopencl as cl


class OpenCLUnavailable(RuntimeError):
    """No usable OpenCL device."""


def kernel_source(name: str) -> str:
    """The text of ``opencl/<name>.cl``."""
    return (files("svdag_opencl") / f"{name}.cl").read_text(encoding="utf-8")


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
        """The built program of ``opencl/<name>.cl`` with ``options`` (cached)."""
        key = (name, options)
        with self._lock:
            prog = self._programs.get(key)
            if prog is None:
                prog = cl.Program(self.context, kernel_source(name)).build(options=list(options))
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


def _pick_device() -> Any:
    wanted = os.environ.get("SVDAG_OPENCL_PLATFORM", "Portable Computing Language").lower()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise OpenCLUnavailable(f"no OpenCL platform: {exc}") from None
    ordered = sorted(platforms, key=lambda p: wanted not in p.name.lower())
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
    """This process's :class:`Device` (created on first use)."""
    device = _pick_device()
    context = cl.Context([device])
    return Device(context=context, queue=cl.CommandQueue(context), device=device)
