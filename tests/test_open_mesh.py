"""Open meshes (issue 15): a LEGO-like part, a box shell without its bottom face, gets stored grasps.

The box's largest faces are ±y (100 × 150 mm): it rests on one of them, and -y is left open
(the brick's underside). The mesh is subdivided before that face is removed, so the hole's rim has more vertices
than the safe repair fills: the part stays open. Its mass comes from the catalog, its centre
of mass from the convex hull (the box's centre). The stored grasps are checked as a closed
part's are (tests/test_precompute.py), with numpy and the box's geometry only: forces balance
the stored gravity, friction cones, joint torques, contacts on the present faces with their
inward normals (none on the missing face), ξ = d_min·min σ recomputed, ranks by ξ. The
part's record says its mass properties are estimated. Also: the catalog's ``com_m``.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh
from reference import numpy_ellipsoid

import jaxgrasp as jg
from db.store import Store
from pipeline.catalog import load_catalog
from pipeline.precompute import PrecomputeOptions, precompute
from tests.reference import robust_order_key

BOX_MM = (100.0, 60.0, 150.0)
OPT = PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=800)  # the shapes of test_precompute
MASS, MU = 0.3, 1.0


def open_box(path):
    b = trimesh.creation.box(BOX_MM).subdivide()
    keep = ~np.isclose(b.triangles_center[:, 1], -BOX_MM[1] / 2)  # the underside (-y) goes
    m = trimesh.Trimesh(b.vertices, b.faces[keep], process=False)
    assert not m.is_watertight
    m.export(path)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    d = tmp_path_factory.mktemp("open")
    open_box(d / "brick.stl")
    (d / "catalog.yaml").write_text(
        f"parts:\n  - {{id: open-brick, mesh: brick.stl, unit: mm, mass_kg: {MASS}, friction: {MU}}}\n"
    )
    out = io.StringIO()
    summary = precompute(d / "catalog.yaml", d / "g.db", OPT, out=out)
    return d, summary, out.getvalue()


def test_open_box_gets_grasps_and_says_estimated(batch):
    d, summary, log = batch
    assert summary["failed"] == 0, log
    with Store(d / "g.db") as st:
        p = st.part("open-brick")
        assert p["status"] == "ok" and p["grasps"] > 0 and p["stable_poses"] == 1
        assert p["mass_properties"] == "estimated" and p["mass_kg"] == MASS
        geo = st.geometry("open-brick")
    half = np.array(BOX_MM) * 1e-3 / 2
    # Σ_m at the hull's centroid, the box's centre: the vertices are the box's corners about it
    assert np.allclose(np.abs(geo["vertices"]).max(axis=0), half, atol=1e-9)


def test_open_box_grasps_hold_independently(batch):
    d, _, _ = batch
    hand = jg.paper_hand()
    tau_max = np.asarray(hand.tau_max)
    half = np.array(BOX_MM) * 1e-3 / 2
    with Store(d / "g.db") as st:
        gs = st.grasps("open-brick")
    assert gs
    for g in gs:
        R = np.array(g["object_in_hand"]["rotation"])
        p = np.array(g["object_in_hand"]["position_m"])
        mg = np.array(g["gravity_hand_N"])
        assert np.linalg.norm(mg) == pytest.approx(MASS * 9.81, rel=1e-9)
        c_m = np.array([f["contact_part_m"] for f in g["fingers"]])
        n_m = np.array([f["normal_part"] for f in g["fingers"]])
        f_h = np.array([f["force_hand_N"] for f in g["fingers"]])
        c_h, n_h = p + c_m @ R.T, n_m @ R.T
        scale = 1.0 + np.abs(f_h).max()
        assert np.abs(f_h.sum(axis=0) + mg).max() <= 1e-6 * scale
        assert np.abs(np.cross(c_h - p, f_h).sum(axis=0)).max() <= 1e-6 * scale
        fn = np.einsum("ij,ij->i", f_h, n_h)
        ft = np.linalg.norm(f_h - fn[:, None] * n_h, axis=1)
        assert np.all(fn > 0) and np.all(ft <= MU * fn + 1e-9)
        tau = np.array([f["torques_Nm"] for f in g["fingers"]])
        assert np.all(np.abs(tau) <= tau_max + 1e-9)
        k = np.argmax(np.abs(n_m), axis=1)
        r = np.arange(4)
        assert np.allclose(np.abs(c_m[r, k]), half[k], atol=1e-9)  # on a face of the box ...
        assert np.allclose(np.abs(n_m[r, k]), 1.0, atol=1e-9) and np.all(n_m[r, k] * c_m[r, k] < 0)  # ... pushing in
        assert not np.any((k == 1) & (c_m[:, 1] < 0))  # ... and never on the missing underside
        q = g["quality"]
        sigma, _, xi = numpy_ellipsoid(c_h, p, q["margin_N"])
        np.testing.assert_allclose(q["sigma"], sigma, rtol=1e-9)
        assert q["xi_N"] == pytest.approx(xi, rel=1e-9)
    keys = [robust_order_key(g) for g in gs]  # the served order (docs/contracts.md)
    assert keys == sorted(keys) and [g["rank"] for g in gs] == list(range(1, len(gs) + 1))


def test_com_m_in_the_catalog(tmp_path):
    open_box(tmp_path / "brick.stl")
    (tmp_path / "c.yaml").write_text(
        "parts:\n"
        "  - {id: a, mesh: brick.stl, unit: mm, mass_kg: 0.3, friction: 1, com_m: [0, 0, 0.01]}\n"
        "  - {id: b, mesh: brick.stl, unit: mm, mass_kg: 0.3, friction: 1, com_m: [0, 0]}\n"
        "  - {id: c, mesh: brick.stl, unit: mm, mass_kg: 0.3, friction: 1, com_m: [0, .nan, 0]}\n"
    )
    cat = load_catalog(tmp_path / "c.yaml")
    assert [p.id for p in cat.parts] == ["a"] and cat.parts[0].com_m == (0.0, 0.0, 0.01)
    assert [lbl for lbl, _ in cat.errors] == ["parts[1] (b)", "parts[2] (c)"]
    assert all("com_m: expected [x, y, z]" in msg for _, msg in cat.errors)
    from pipeline.mesh import load_mesh_part

    part = load_mesh_part("a", tmp_path / "brick.stl", 1e-3, 0.3, com_m=cat.parts[0].com_m, n_points=200)
    np.testing.assert_allclose(part.com_in_file, [0.0, 0.0, 0.01])
    assert part.open_surface and "com_m" in part.repaired[-1]
