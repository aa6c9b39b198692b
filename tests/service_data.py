"""The grasp database shared by the service tests: one precompute of a box part, built once
per session (a module-level cache, so tests/test_service.py and tests/test_service_server.py
share it), plus a part with no grasps yet.

Each test that writes gets its own copy (:func:`db_copy`).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import trimesh

BOX_MM = (100.0, 60.0, 150.0)
PART = "box-part"
EMPTY = "empty-part"
_CACHE: dict = {}


def box_mesh_m() -> trimesh.Trimesh:
    """The part's mesh in Σ_m [m] (a box is centred on its centre of mass)."""
    return trimesh.creation.box(tuple(x * 1e-3 for x in BOX_MM))


def service_db(tmp_path_factory) -> dict:
    """{"dir", "db", "catalog"}: a database with PART (2 stable poses, its grasps, its
    geometry) and EMPTY (no grasps); built once."""
    if "db" not in _CACHE:
        from db.store import Store
        from pipeline.precompute import PrecomputeOptions, precompute

        d = tmp_path_factory.mktemp("service-db")
        trimesh.creation.box(BOX_MM).export(d / "box.stl")
        (d / "catalog.yaml").write_text(
            f"hand: paper\nparts:\n  - {{id: {PART}, mesh: box.stl, unit: mm, mass_kg: 0.5, friction: 1.0}}\n"
        )
        import io

        precompute(
            d / "catalog.yaml",
            d / "g.db",
            PrecomputeOptions(max_poses=2, yaws=(0.0,), n_candidates=800),
            out=io.StringIO(),
        )
        with Store(d / "g.db") as st:
            st.upsert_part(EMPTY, "mesh", 1.0, 0.5)
        _CACHE["db"] = {"dir": d, "db": d / "g.db", "catalog": d / "catalog.yaml"}
    return _CACHE["db"]


def db_copy(src: Path, dst: Path) -> Path:
    """A consistent copy of a database file (SQLite's backup API, WAL included)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    a, b = sqlite3.connect(src), sqlite3.connect(dst)
    with b:
        a.backup(b)
    a.close()
    b.execute("PRAGMA journal_mode = WAL")
    b.close()
    return dst


__all__ = ["BOX_MM", "PART", "EMPTY", "box_mesh_m", "service_db", "db_copy"]
