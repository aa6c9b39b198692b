"""graspdb pipeline: from a part catalog to ranked grasps in the store, and what shows them.

The batch turns the parts the cell will pick (meshes and stereo captures) into the ranked
grasps the service serves; the same package draws them in rerun and reproduces the paper.

* :mod:`pipeline.catalog`: the catalog YAML, validated entry by entry;
* :mod:`pipeline.mesh`: a mesh file → Σ_m, mass, surface points, stable poses;
* :mod:`pipeline.capture`: a stereo capture folder → the part's cleaned cloud, Σ_m, ``part_in_world``;
* :mod:`pipeline.stereo_render`: a synthetic stereo rig that renders capture folders with ground truth;
* :mod:`pipeline.candidates`: four-finger contact candidates, evaluated in one engine batch;
* :mod:`pipeline.precompute`: the batch (catalog → synthesis → store), also ``python -m pipeline.precompute``;
* :mod:`pipeline.samples`: the sample catalog of ``graspdb demo``;
* :mod:`pipeline.inspection`: rerun recordings of a part's or a run's grasps;
* :mod:`pipeline.examples`: the paper's Examples 1 and 3 (data in ``pipeline/data/``);
* :mod:`pipeline.control_sim`: the Sec. 4 force controller simulated on a stored or Example 3 grasp.

It imports :mod:`jaxgrasp` and :mod:`db`, never :mod:`service` or the command line
(:mod:`graspdb.cli`); see docs/contracts.md, "The packages".
"""
