"""The content-addressed DAG store: files and statistics under the data directory.

May import: :mod:`svdag_service.settings`, :mod:`svdag_service.fileio` and :mod:`svdag`;
never :mod:`svdag_opencl` nor any other package of the service.
"""
