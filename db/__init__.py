"""graspdb store: the SQLite schema, migrations and the atomic reads and writes of ranked grasps.

:class:`db.store.Store` is the whole interface (see its module docstring). The nightly batch
(issue 4) writes through it; the CLI and the REST service read through it.
"""

from db.store import SCHEMA_VERSION, Store, StoreError

__all__ = ["SCHEMA_VERSION", "Store", "StoreError"]
