"""graspdb store: the SQLite schema, migrations and the atomic reads and writes of ranked grasps.

(Lands with the nightly-batch issue; nothing here yet.)
"""
