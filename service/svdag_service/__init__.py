"""svdag_service: the builder, the tracer and the HTTP service around them.

Subpackages, with the one-way import direction that ``make lint`` checks
(import-linter, ``[tool.importlinter]`` in ``pyproject.toml``)::

    cli  ->  api, worker  ->  metrics  ->  jobs, storage, tracer, builder
         ->  settings  ->  svdag_opencl (kernels, device)  ->  svdag (client)

- :mod:`.builder`: mesh to minimal DAG (voxelize on OpenCL, reduce).
- :mod:`.tracer`: rays and renders through DAGs on OpenCL, test rays.
- :mod:`.jobs`: job records, the shared job state (SQLite or Redis), the queue.
- :mod:`.storage`: the content-addressed DAG store.
- :mod:`.worker`: the build worker and its builder child process.
- :mod:`.api`: the HTTP routes (FastAPI).
- :mod:`.cli`: ``svdag build``, ``reduce``, ``serve``, ``worker``.
- :mod:`.settings`: every setting, read from ``SVDAG_*`` variables.
"""

BUILDER_VERSION = "svdag-builder/1"
