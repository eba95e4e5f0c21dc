"""The build worker: takes jobs from the queue and builds them in a child process.

May import: jobs, storage, builder, tracer, settings and :mod:`svdag`; never api or cli.
"""
