"""svdag_opencl: the OpenCL kernels (``*.cl``) and the host code that compiles them.

:mod:`svdag_opencl.device` opens this process's OpenCL context on PoCL's CPU device
(or the platform a process names with :func:`svdag_opencl.device.configure`), builds
the programs of the ``.cl`` files beside it (with the ``-D`` constants of
:mod:`svdag_opencl.constants`) and caches them. The builder and the tracer of :mod:`svdag_service`
wrap each kernel in a typed function of their own.

May import: :mod:`svdag` (the client package) and third-party packages; never
:mod:`svdag_service`.
"""
