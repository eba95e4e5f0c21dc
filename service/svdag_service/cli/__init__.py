"""The service's commands of ``svdag``: ``build``, ``reduce``, ``convert``, ``serve``,
``worker``.

May import anything of the service: it is the top of the import graph.
"""
