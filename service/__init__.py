"""graspdb service: the REST API (v1) that serves ranked grasps and pick plans to the cell.

The cell asks, per picked part, for the best stored grasp placed where its vision sees the
part; this package answers from the store without computing grasps itself.

* :mod:`service.app`: ``create_app(db_path, ...)`` builds the FastAPI app (``graspdb serve``);
* :mod:`service.models`: the request and response models (the published OpenAPI schema);
* :mod:`service.plan`: pick plans by eq. (51) and the stable-pose match;
* :mod:`service.localize`: the registration of a stored part model to a capture's cloud.

It imports :mod:`db` and :mod:`pipeline` (stereo captures, and the batch it starts for
``POST /v1/runs`` as ``python -m pipeline.precompute``), never the command line above it.
The endpoints and formats are in docs/contracts.md, "REST API (v1)".
"""
