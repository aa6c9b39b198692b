"""The one-pose box batch shared by tests/test_precompute.py and tests/test_inspect.py.

Both modules need the same thing: ``precompute`` of the 100 x 60 x 150 mm box (0.5 kg, μ = 1)
with one stable pose, one yaw and 800 candidates. It is run once per session (a module-level
cache, as tests/service_data.py does for the service's two-pose database) and each module gets
its own copy of the folder, so a module that writes (a rerun, a new part) leaves the others'
data alone.

The catalog also lists a part whose mesh is missing: tests/test_precompute.py checks that it
is reported and the rest kept. The box's stored records do not depend on it (its inputs hash
covers only its own mesh, metadata and options).
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import trimesh

from tests.service_data import db_copy

BOX_MM = (100.0, 60.0, 150.0)
PART = "box-part"
MU = 1.0
BROKEN = "broken"
CATALOG = (
    "hand: paper\nparts:\n"
    f"  - {{id: {PART}, mesh: box.stl, unit: mm, mass_kg: 0.5, friction: {MU}}}\n"
    f"  - {{id: {BROKEN}, mesh: missing.stl, mass_kg: 1, friction: 1}}\n"
)
_CACHE: dict = {}


def options():
    """The batch's options (one pose, one yaw, 800 candidates)."""
    from pipeline.precompute import PrecomputeOptions

    return PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=800)


def _built(tmp_path_factory) -> dict:
    if "box" not in _CACHE:
        from pipeline.precompute import precompute

        d = tmp_path_factory.mktemp("box-batch")
        trimesh.creation.box(BOX_MM).export(d / "box.stl")
        (d / "catalog.yaml").write_text(CATALOG)
        out = io.StringIO()
        summary = precompute(d / "catalog.yaml", d / "g.db", options(), out=out)
        _CACHE["box"] = {"dir": d, "summary": summary, "log": out.getvalue()}
    return _CACHE["box"]


def box_batch(tmp_path_factory, name: str) -> tuple[Path, dict, str]:
    """(folder, summary, log) of the shared batch; the folder (box.stl, catalog.yaml, g.db) is
    a fresh copy named after ``name``, the summary and log those of the one run."""
    b = _built(tmp_path_factory)
    d = tmp_path_factory.mktemp(name)
    for f in ("box.stl", "catalog.yaml"):
        shutil.copy(b["dir"] / f, d / f)
    db_copy(b["dir"] / "g.db", d / "g.db")
    return d, dict(b["summary"]), b["log"]


__all__ = ["BOX_MM", "PART", "MU", "BROKEN", "options", "box_batch"]
