"""Build jobs: their records, the shared job state with leases, and the queue.

- :mod:`.models`: the records (:class:`~.models.Job`, :class:`~.models.Lease`, ...) and
  the job statuses.
- :mod:`.state`: the :class:`~.state.JobState` protocol, pagination cursors and the
  error of a job whose worker was lost.
- :mod:`.sqlite_state`, :mod:`.redis_state`: its SQLite and Redis implementations.
- :mod:`.factory`: :func:`~.factory.open_job_state`, the one the settings name.
- :mod:`.huey_queue`: :class:`~.huey_queue.JobQueue`, the Huey wake-up messages.

Imports run one way: models <- state <- sqlite_state, redis_state, huey_queue <- factory.

May import: :mod:`svdag_service.settings`, :mod:`svdag_service.fileio` and :mod:`svdag`;
never :mod:`svdag_opencl` nor any other package of the service.
"""
