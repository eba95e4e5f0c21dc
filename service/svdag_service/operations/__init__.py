"""What the API does, without HTTP: submitting builds, cancelling jobs, removing DAGs,
and the per-key limits they respect. Routes call these and turn their exceptions into
answers.

May import: tracer, builder, jobs, storage, access, settings, fileio and :mod:`svdag`;
never api, worker, cli or metrics (``make lint``'s contracts).
"""
