"""graspdb store: the SQLite schema, migrations and the atomic reads and writes of ranked grasps.

The batch, the command line and the service share one database file and must never see a
part's grasps half replaced; :class:`db.store.Store` is the whole interface (its module
docstring has the model, docs/contracts.md "Database" the schema). The batch
(:mod:`pipeline.precompute`) writes through it; the command line and the REST service read
through it. It imports nothing of the other packages.
"""

from db.store import SCHEMA_VERSION, Store, StoreError

__all__ = ["SCHEMA_VERSION", "Store", "StoreError"]
