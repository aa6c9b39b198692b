"""graspdb service: the FastAPI app that serves ranked grasps and pick plans to the cell.

(Lands with the REST-service issue; nothing here yet.)
"""
