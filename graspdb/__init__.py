"""graspdb: the top of the import graph, the ``graspdb`` command line (:mod:`graspdb.cli`).

The project's packages import one way: ``jaxgrasp`` (the numerical core) <- ``db`` (the SQLite
store) <- ``pipeline`` (the batch, inspection, the paper's examples) <- ``service`` (the REST
API) <- ``graspdb`` (the command line, which may import all of them). ``tests/test_layout.py``
checks the graph. This package holds only the command line; importing it loads nothing else.
"""
