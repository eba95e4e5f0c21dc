"""The content-addressed DAG store: files and statistics under the data directory.

May import: :mod:`svdag_service.settings` and :mod:`svdag`; nothing else of the service.
"""
