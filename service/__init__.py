"""graspdb service: the FastAPI app that serves ranked grasps and pick plans to the cell.

``service.app.create_app(db_path, ...)`` builds the app (run by ``graspdb serve``);
``service.models`` holds the request and response models, ``service.plan`` the pick plans
(eq. (51)), ``service.localize`` the registration of a part model to a capture's cloud.
"""
