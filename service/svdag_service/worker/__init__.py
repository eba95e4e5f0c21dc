"""The build worker: takes jobs from the queue and builds them in a child process.

- :mod:`.worker`: :class:`~.worker.Worker`, the consumer loop (claim, lease, store,
  maintenance) and ``svdag worker``'s :func:`~.worker.run_worker`.
- :mod:`.process`: :class:`~.process.Builder`, the worker's side of its builder child
  (start, stop, run one build to an :class:`~.process.Outcome`).
- :mod:`.child`: the builder child itself (:func:`~.child.builder_main`).
- :mod:`.messages`: the messages between the two.
- :mod:`.constants`: intervals, back-off and the warm-up build (what no operator sets).

May import: every package of the service below it (operations, metrics, builder, tracer,
jobs, storage, access, settings, fileio), :mod:`svdag_opencl` and :mod:`svdag`; never api
or cli.
"""
