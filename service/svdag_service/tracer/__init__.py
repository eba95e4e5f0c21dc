"""The tracer: DAGs on the OpenCL device, rays through them, renders and test rays.

- :mod:`.layout`: the device layout of a DAG's payload, DAGs on the device (their cache).
- :mod:`.tracing`: rays through a DAG, each tracing kernel wrapped in a typed function.
- :mod:`.render`: pictures (primary rays, shadows, ambient occlusion).
- :mod:`.view`: a render's camera parameters, their defaults and limits (no OpenCL).
- :mod:`.testrays`: the rays every new DAG is checked with against its mesh.
- :mod:`.tracer`: the API process's :class:`~.tracer.Tracer` (device handles of
  stored DAGs, tracing off the event loop).

May import: :mod:`svdag_opencl`, :mod:`svdag_service.storage` (the open DAGs it traces),
:mod:`svdag_service.settings`, :mod:`svdag_service.fileio` and :mod:`svdag`; never jobs,
access, builder, operations, metrics, worker, api or cli.
"""
