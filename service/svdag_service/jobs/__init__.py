"""Build jobs: their records, the shared job state with leases, and the queue.

- :mod:`.state`: the job models, the :class:`~.state.JobState` protocol, its SQLite
  implementation and the Huey queue.
- :mod:`.redis_state`: the Redis implementation of the job state.

May import: :mod:`svdag_service.settings` and :mod:`svdag`; never builder, tracer,
storage, worker, api or cli.
"""
