"""graspdb pipeline: inputs (catalog, meshes, stereo captures), candidates and batch orchestration.

Today it holds the paper's worked examples (:mod:`pipeline.examples`) and the ``graspdb``
command line (:mod:`pipeline.cli`); the nightly batch over a part catalog builds on them.
"""
