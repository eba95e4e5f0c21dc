"""svdag_service: the builder, the tracer and the HTTP service around them.

Subpackages, with the one-way import direction that ``make lint`` checks
(import-linter, ``[tool.importlinter]`` in ``pyproject.toml``): each may import those
below it, never one above it or beside it on its line::

    cli
    api | worker
    metrics | operations
    tracer | builder
    jobs | storage | access
    settings | fileio
    svdag_opencl (kernels, device)
    svdag (client)

Besides, the builder imports none of jobs, storage and access, the tracer neither jobs
nor access, and jobs, storage, access, settings and fileio no OpenCL.

- :mod:`.builder`: mesh to minimal DAG (voxelize on OpenCL, reduce).
- :mod:`.tracer`: rays and renders through DAGs on OpenCL, test rays.
- :mod:`.jobs`: job records, the shared job state (SQLite or Redis), the queue.
- :mod:`.storage`: the content-addressed DAG store.
- :mod:`.access`: API keys, their scopes and limits, request rates.
- :mod:`.operations`: what the API does (submit, cancel, remove), without HTTP.
- :mod:`.worker`: the build worker and its builder child process.
- :mod:`.api`: the HTTP routes (FastAPI).
- :mod:`.metrics`: the API's Prometheus metrics.
- :mod:`.cli`: ``svdag build``, ``reduce``, ``serve``, ``worker``.
- :mod:`.settings`: every setting, read from ``SVDAG_*`` variables.
- :mod:`.fileio`: file writes that are atomic and durable.
"""

BUILDER_VERSION = "svdag-builder/1"
