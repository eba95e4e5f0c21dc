"""svdag_opencl: the OpenCL kernels (``*.cl``) and the host code that compiles them.

:mod:`svdag_opencl.device` opens this process's OpenCL context on PoCL's CPU device
(or the platform ``SVDAG_OPENCL_PLATFORM`` names), builds the programs of the ``.cl``
files beside it and caches them. The builder and the tracer of :mod:`svdag_service`
wrap each kernel in a typed function of their own.

May import: :mod:`svdag` (the client package) and third-party packages; never
:mod:`svdag_service`.
"""
