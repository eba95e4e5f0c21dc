"""What the API does, without HTTP: submitting builds, cancelling jobs, removing DAGs,
and the per-key limits they respect. Routes call these and turn their exceptions into
answers.

May import: jobs, storage, access, settings and :mod:`svdag`; never api, worker or cli.
"""
