"""jaxgrasp.robust: the batched robust metric against a naive per-sample loop, the nominal
model, a constructed edge-of-reach grasp, and bad input.

The reference re-draws the samples with numpy from the documented draw layout, displaces the
part with scipy's rotation vector, finds every finger's landing point by brute force over all
compatible surface samples, and evaluates each sample alone through the public
:func:`jaxgrasp.synthesis.evaluate` (branches fixed to the nominal ones) and
:func:`jaxgrasp.disturbance_ellipsoid`.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt
from scipy.spatial.transform import Rotation

import jaxgrasp as jg
from jaxgrasp import robust as RB
from jaxgrasp import synthesis as S
from pipeline.examples import EXAMPLE_R_HM, example_p_m, mirror_point_set, paper_examples

HAND = jg.paper_hand()
R0 = np.asarray(EXAMPLE_R_HM)
P0 = np.asarray(example_p_m("example_3_initial"))


@pytest.fixture(scope="module")
def mirror():
    pts, nrm, idx = mirror_point_set()
    ex = paper_examples()
    mass = ex["example_3"]["derived_not_printed"]["mass_kg"]
    mu = ex["hand_sec_2_1"]["friction_mu_urethane_mirror"]
    return pts, nrm, idx, mass, mu


def _pose(pts, nrm, idx, dp=(0.0, 0.0, 0.0), q_s=(0.0, 0.0)):
    return RB.GraspPose(pts[idx], nrm[idx], R0, P0 + np.asarray(dp), np.asarray(q_s, float))


def _nominal(pose, mass, mu):
    ch = pose.p_m + pose.contacts_m @ pose.R_hm.T
    nh = pose.normals_m @ pose.R_hm.T
    ev = S.evaluate(HAND, ch[None], nh[None], pose.q_s[None], pose.p_m[None], mass * S.G_MS2 * S.GRAVITY_H, mu)
    xi = float(jg.disturbance_ellipsoid(ch, pose.p_m, ev.margin[0]).xi) if np.isfinite(ev.margin[0]) else -np.inf
    return float(ev.margin[0]), xi, ev.branches[0], ch


def _reference(pose, pts, nrm, mass, mu, u, R_hw):
    """Per sample (reachable, V*, ξ) by a numpy/scipy re-derivation and the public API."""
    margin0, _, br0, _ = _nominal(pose, mass, mu)
    z = np.random.default_rng(u.seed).standard_normal((u.samples, 23))
    spacing = []
    compatible = []
    for i in range(4):
        ok = np.flatnonzero(nrm @ pose.normals_m[i] >= 0.5)
        compatible.append(ok)
        near = ok[np.argsort(np.linalg.norm(pts[ok] - pose.contacts_m[i], axis=1), kind="stable")[:128]]
        Q = np.unique(pts[near], axis=0)
        D = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
        np.fill_diagonal(D, np.inf)
        spacing.append(np.median(D.min(axis=1)))
    out = []
    for zs in z:
        R = Rotation.from_rotvec(u.rotation_rad * zs[3:6]).as_matrix() @ pose.R_hm
        p = pose.p_m + R_hw @ (u.position_m * zs[0:3])
        ch, nh, on = np.zeros((4, 3)), np.zeros((4, 3)), True
        for i in range(4):
            t = pose.p_m + pose.R_hm @ pose.contacts_m[i] + u.contact_m * zs[6 + 3 * i : 9 + 3 * i]
            x = R.T @ (t - p)
            ok = compatible[i]
            j = ok[np.argmin(np.linalg.norm(pts[ok] - x, axis=1))]
            s, n = pts[j], nrm[j]
            c = x - np.dot(x - s, n) * n
            on &= np.linalg.norm(c - s) <= 2.0 * spacing[i]
            ch[i], nh[i] = p + R @ c, R @ n
        com = p + R @ (u.com_m * zs[20:23])
        m_s = mass * max(1.0 + u.mass_rel * zs[19], 0.05)
        mu_s = mu * max(1.0 + u.friction_rel * zs[18], 0.05)
        if not (on and np.isfinite(margin0)):
            out.append((False, -np.inf, -np.inf))
            continue
        mg = m_s * 9.81 * np.array([0.0, 1.0, 0.0])
        ev = S.evaluate(HAND, ch[None], nh[None], pose.q_s[None], com[None], mg, mu_s, branches=br0[None])
        V = float(ev.margin[0])
        xi = float(jg.disturbance_ellipsoid(ch, com, V).xi) if np.isfinite(V) else -np.inf
        out.append((bool(np.isfinite(V)), V, xi))
    return out


def test_batched_equals_a_naive_loop_over_the_samples(mirror):
    pts, nrm, idx, mass, mu = mirror
    u = RB.uncertainty(
        position_m=[0.001, 0.0015, 0.0008], rotation_deg=1.0, friction_rel=0.3, mass_rel=0.1,
        com_m=0.003, contact_m=0.0007, samples=24, seed=7,
    )  # fmt: skip
    R_hw = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix() @ RB.R_HW_CELL  # a yawed grasp
    poses = [_pose(pts, nrm, idx), _pose(pts, nrm, idx, dp=(-0.002, 0.0, -0.001), q_s=(0.004, 0.0))]
    res = RB.robust_evaluate(HAND, poses, pts, nrm, mass, mu, u, R_hw=R_hw)
    for g, pose in enumerate(poses):
        ref = _reference(pose, pts, nrm, mass, mu, u, R_hw)
        reach = np.array([r[0] for r in ref])
        np.testing.assert_array_equal(res.reachable[g], reach)
        assert 0 < reach.sum() < u.samples  # the case exercises both outcomes
        V = np.array([r[1] for r in ref])
        xi = np.array([r[2] for r in ref])
        np.testing.assert_allclose(res.margin[g][reach], V[reach], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.xi[g][reach], xi[reach], rtol=0, atol=1e-9)
        holds = reach & (V > 0)
        assert res.p_hold[g] == holds.mean()
        assert res.p_hold_se[g] == pytest.approx(np.sqrt(holds.mean() * (1 - holds.mean()) / u.samples), abs=1e-15)
        assert res.xi_q05[g] == pytest.approx(np.quantile(np.where(holds, xi, 0.0), 0.05), abs=1e-9)
        margin0, xi0, _, _ = _nominal(pose, mass, mu)
        assert res.nominal_margin[g] == pytest.approx(margin0, abs=1e-9)
        assert res.nominal_xi[g] == pytest.approx(xi0, abs=1e-9)


def test_grasps_in_chunks_equal_one_grasp_at_a_time(mirror):
    """More grasps than one device chunk (RB.GRASP_CHUNK): every grasp's samples as when it is
    evaluated alone (the chunks' padding and order change nothing but rounding)."""
    pts, nrm, idx, mass, mu = mirror
    rng = np.random.default_rng(5)
    G = RB.GRASP_CHUNK + 3
    poses = [_pose(pts, nrm, idx, dp=rng.normal(0.0, 0.001, 3) * (g > 0), q_s=np.abs(rng.normal(0.0, 0.002, 2)) * (g > 0))
             for g in range(G)]  # fmt: skip
    u = RB.uncertainty(position_m=[0.001] * 3, rotation_deg=1.0, friction_rel=0.2, samples=16, seed=3)
    res = RB.robust_evaluate(HAND, poses, pts, nrm, mass, mu, u)
    assert res.p_hold.min() < res.p_hold.max()  # the grasps differ, and some hold
    for g, pose in enumerate(poses):
        one = RB.robust_evaluate(HAND, [pose], pts, nrm, mass, mu, u)
        np.testing.assert_array_equal(res.reachable[g], one.reachable[0])
        np.testing.assert_allclose(res.contacts_h[g], one.contacts_h[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.margin[g], one.margin[0], rtol=0, atol=1e-9)
        assert res.p_hold[g] == one.p_hold[0]


def test_zero_uncertainty_is_the_nominal_evaluation(mirror):
    pts, nrm, idx, mass, mu = mirror
    pose = _pose(pts, nrm, idx)
    margin0, xi0, _, ch0 = _nominal(pose, mass, mu)
    assert margin0 > 0
    res = RB.robust_evaluate(HAND, [pose], pts, nrm, mass, mu, RB.uncertainty(samples=16))
    np.testing.assert_allclose(res.contacts_h[0], np.broadcast_to(ch0, (16, 4, 3)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.margin[0], margin0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.xi[0], xi0, rtol=0, atol=1e-9)
    assert res.p_hold[0] == 1.0 and res.p_hold_se[0] == 0.0
    assert res.xi_q05[0] == pytest.approx(xi0, abs=1e-9)


def test_one_branch_ik_is_that_branch_of_the_full_ik():
    """The IK of one branch (kinematics._ik_branch: the robust rows, the envelope gradient) against the
    four-branch IK, branch by branch: the same validity and the joints to rounding (XLA fuses
    the one-branch program differently)."""
    import jax

    from jaxgrasp.kinematics import _finger, _fk, _frames, _ik, _ik_branch

    rng = np.random.default_rng(3)
    for i in range(4):
        F = _finger(HAND, i)
        q = rng.uniform(np.asarray(F.lo), np.asarray(F.hi), (300, 5))
        if i >= 2:
            q[:, 0] = 0.0
        p = np.asarray(_fk(F, q)) + rng.normal(0.0, 0.002, (300, 3)) * (rng.uniform(size=(300, 1)) < 0.3)
        n = np.asarray(_frames(F, q)[1])
        full = jax.jit(_ik)(F, p, n, q[:, 0])
        for k in range(4):
            one = jax.jit(jax.vmap(_ik_branch, in_axes=(None, 0, 0, 0, None)))(F, p, n, q[:, 0], k)
            np.testing.assert_allclose(np.asarray(one[0]), np.asarray(full.q)[:, k], rtol=0, atol=1e-12)
            np.testing.assert_array_equal(np.asarray(one[1]), np.asarray(full.valid)[:, k])
        assert np.asarray(full.valid).any()


def test_edge_of_the_object_area_holds_less_often_than_its_centre(mirror):
    """Example 3's contacts admit the object in a region of a few mm (the object area in
    p_m,xz). Rastered at 0.25 mm, the cell deepest inside it (central) and a cell on its
    boundary next to a corner (one step from losing reach in two directions): under 0.5 mm
    position error the edge grasp holds measurably less often."""
    pts, nrm, idx, mass, mu = mirror
    g = np.arange(-0.006, 0.003, 0.00025)
    X, Z = np.meshgrid(g, g, indexing="ij")
    P = P0 + np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    c, n = pts[idx] @ R0.T, nrm[idx] @ R0.T
    ev = S.evaluate(HAND, P[:, None] + c, np.broadcast_to(n, (len(P), 4, 3)), np.zeros((len(P), 2)), P,
                    mass * S.G_MS2 * S.GRAVITY_H, mu)  # fmt: skip
    ok = (ev.margin > 0).reshape(X.shape)
    assert 20 < ok.sum() < ok.size - 20
    depth = distance_transform_edt(ok)
    centre = np.unravel_index(np.argmax(depth), ok.shape)
    # Edge: a holding cell with the most non-holding neighbours (a corner of the area).
    pad = np.pad(ok, 1)
    free = sum(
        (~pad[1 + a : pad.shape[0] - 1 + a, 1 + b : pad.shape[1] - 1 + b]) for a in (-1, 0, 1) for b in (-1, 0, 1)
    )
    edge = np.unravel_index(np.argmax(np.where(ok, free, -1)), ok.shape)
    poses = [_pose(pts, nrm, idx, dp=(X[k], 0.0, Z[k])) for k in (centre, edge)]
    u = RB.uncertainty(position_m=[0.0005, 0.0005, 0.0005], samples=128, seed=3)
    res = RB.robust_evaluate(HAND, poses, pts, nrm, mass, mu, u)
    assert res.nominal_margin.min() > 0  # both hold at their nominal configuration
    assert res.p_hold[1] + 3 * (res.p_hold_se[0] + res.p_hold_se[1]) < res.p_hold[0]
    assert res.xi_q05[1] <= res.xi_q05[0]


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"position_m": [-0.001, 0.0, 0.0]}, "position_m[0]"),
        ({"position_m": [0.0, float("nan"), 0.0]}, "position_m[1]"),
        ({"position_m": [0.001, 0.001]}, "position_m"),
        ({"position_m": 0.001}, "position_m"),
        ({"rotation_deg": -1.0}, "rotation_deg"),
        ({"friction_rel": float("inf")}, "friction_rel"),
        ({"mass_rel": "0.1"}, "mass_rel"),
        ({"com_m": -0.002}, "com_m"),
        ({"contact_m": float("nan")}, "contact_m"),
        ({"samples": 0}, "samples"),
        ({"samples": 2.5}, "samples"),
        ({"samples": True}, "samples"),
    ],
)
def test_bad_uncertainty_is_a_clear_error_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match="^part-x: uncertainty: " + re.escape(field) + ":"):
        RB.uncertainty(where="part-x: uncertainty", **kwargs)


def test_rotation_is_given_in_degrees_and_round_trips():
    u = RB.uncertainty(position_m=[0.001, 0.002, 0.003], rotation_deg=2.0, friction_rel=0.2, samples=64)
    assert u.rotation_rad == pytest.approx(np.radians(2.0))
    v = RB.uncertainty(**RB.as_mapping(u))
    np.testing.assert_array_equal(v.position_m, u.position_m)
    assert v._replace(position_m=None) == pytest.approx(u._replace(position_m=None))
    assert RB.as_mapping(u)["rotation_deg"] == pytest.approx(2.0)


def test_robust_order_is_p_hold_then_xi_q05():
    order = RB.robust_order([0.9, 0.95, 0.9, 0.5], [3.0, 1.0, 4.0, 9.0])
    assert order.tolist() == [1, 2, 0, 3]


# ----------------------------------------------------------------------------------------
# The catalog's uncertainty model


def _catalog(tmp_path, top: str = "", part: str = "", capture_part: str = ""):
    from pipeline.catalog import load_catalog

    (tmp_path / "box.stl").write_text("solid x\nendsolid x\n")  # the catalog checks the file exists
    (tmp_path / "scan").mkdir(exist_ok=True)
    text = "hand: paper\n" + top + "parts:\n"
    text += f"  - {{id: box-part, mesh: box.stl, mass_kg: 1.0, friction: 0.8{part}}}\n"
    text += f"  - {{id: scan-part, capture: scan, mass_kg: 1.0, friction: 0.8{capture_part}}}\n"
    (tmp_path / "catalog.yaml").write_text(text)
    return load_catalog(tmp_path / "catalog.yaml")


def test_catalog_defaults_top_level_and_part_overrides(tmp_path):
    cat = _catalog(tmp_path)
    assert not cat.errors
    box, scan = cat.parts
    got = RB.as_mapping(box.uncertainty)
    assert got.pop("position_m") == RB.DEFAULTS["position_m"]
    assert got == pytest.approx({k: v for k, v in RB.DEFAULTS.items() if k != "position_m"})
    assert scan.uncertainty.com_m == RB.CAPTURE_COM_M > box.uncertainty.com_m  # captures: larger COM σ
    cat = _catalog(
        tmp_path,
        top="uncertainty: {position_m: [0.002, 0.003, 0.004], rotation_deg: 2, samples: 64}\n",
        part=", uncertainty: {friction_rel: 0.3, samples: 32}",
    )
    box, scan = cat.parts
    np.testing.assert_array_equal(box.uncertainty.position_m, [0.002, 0.003, 0.004])
    assert box.uncertainty.rotation_rad == pytest.approx(np.radians(2.0))
    assert (box.uncertainty.friction_rel, box.uncertainty.samples) == (0.3, 32)
    assert (scan.uncertainty.friction_rel, scan.uncertainty.samples) == (RB.DEFAULTS["friction_rel"], 64)
    zero = (
        "uncertainty: {position_m: [0, 0, 0], rotation_deg: 0, friction_rel: 0, mass_rel: 0, com_m: 0, contact_m: 0}\n"
    )
    for spec in _catalog(tmp_path, top=zero).parts:  # all zeros: the nominal model, captures too
        u = spec.uncertainty
        assert not u.position_m.any() and u.rotation_rad == u.friction_rel == u.mass_rel == u.com_m == u.contact_m == 0


@pytest.mark.parametrize(
    "part, match",
    [
        (", uncertainty: {com: 0.01}", r"parts\[0\] \(box-part\): uncertainty: unknown key\(s\) com "),
        (", uncertainty: {mass_rel: -0.1}", r"parts\[0\] \(box-part\): uncertainty: mass_rel: .*>= 0"),
        (", uncertainty: {contact_m: .nan}", r"parts\[0\] \(box-part\): uncertainty: contact_m: .*finite"),
        (", uncertainty: {position_m: [0.001, .inf, 0]}", r"parts\[0\] \(box-part\): uncertainty: position_m\[1\]"),
        (", uncertainty: {samples: 0}", r"parts\[0\] \(box-part\): uncertainty: samples: must be an integer >= 1"),
        (", uncertainty: 0.001", r"parts\[0\] \(box-part\): uncertainty: expected a mapping"),
    ],
)
def test_bad_part_uncertainty_names_the_part_and_the_field(tmp_path, part, match):
    cat = _catalog(tmp_path, part=part)
    assert [p.id for p in cat.parts] == ["scan-part"]  # the bad part is left out, the rest kept
    ((label, msg),) = cat.errors
    assert "catalog.yaml" in msg
    assert re.search(match, msg), msg


@pytest.mark.parametrize(
    "top, match",
    [
        ("uncertainty: {seed: 3}\n", r"catalog.yaml: uncertainty: unknown key\(s\) seed"),
        ("uncertainty: {rotation_deg: -2}\n", r"catalog.yaml: uncertainty: rotation_deg: "),
        ("uncertainty: {samples: 2.5}\n", r"catalog.yaml: uncertainty: samples: "),
    ],
)
def test_bad_top_level_uncertainty_is_a_file_error(tmp_path, top, match):
    from pipeline.catalog import CatalogError

    with pytest.raises(CatalogError, match=match):
        _catalog(tmp_path, top=top)


# ----------------------------------------------------------------------------------------
# Stored and ranked

EYE3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _rec(pose, xi, p_hold=None, xi_q05=0.0, tag=""):
    r = {"stable_pose": pose, "quality": {"margin_N": xi / 2, "xi_N": xi}, "tag": tag,
         "object_in_hand": {"position_m": [0.0, 0.3, 0.0], "rotation": EYE3}, "prismatic_m": [0.0, 0.0]}  # fmt: skip
    if p_hold is not None:
        r["robust"] = {"p_hold": p_hold, "p_hold_se": 0.01, "xi_q05_N": xi_q05, "samples": 256}
    return r


def test_robust_selection_keeps_the_robust_best_of_each_pose_and_orientation():
    """The batch's choice of which optima to store (pipeline.precompute._robust_selection)
    against a naive sort per (pose, orientation): the n_keep best by P(hold), ξ_q05, ξ."""
    from types import SimpleNamespace

    from pipeline.precompute import _robust_selection

    rng = np.random.default_rng(7)
    recs, gs = [], []
    for pose, o, n in [(0, 0, 6), (0, 1, 4), (1, 0, 6)]:
        for _ in range(n):
            xi = float(rng.uniform(10, 30))
            # coarse P(hold) values so that ties fall through to ξ_q05 and ξ
            recs.append(_rec(pose, xi, float(rng.choice([0.25, 0.5, 0.75])), float(rng.choice([0.0, 1.0]))))
            gs.append(SimpleNamespace(orientation=o, margin=xi / 2 + float(rng.normal(0, 2))))
    kept, sel = _robust_selection(recs, gs, 5)
    want, changed = [], 0
    for pose, o in [(0, 0), (0, 1), (1, 0)]:
        js = [j for j in range(len(recs)) if recs[j]["stable_pose"] == pose and gs[j].orientation == o]
        key = lambda j: (-recs[j]["robust"]["p_hold"], -recs[j]["robust"]["xi_q05_N"], -recs[j]["quality"]["xi_N"])
        best = sorted(js, key=key)[:5]
        nominal = sorted(js, key=lambda j: -gs[j].margin)[:5]
        changed += set(best) != set(nominal)
        want += best
    assert kept == [recs[j] for j in sorted(want)]  # the input order is kept
    assert sel["evaluated"] == 16 and sel["kept"] == 14 and sel["groups"] == 3
    assert sel["groups_changed"] == changed
    assert all(b >= a for _, _, a, b in sel["top1"])  # the kept set's robust best is never worse


def _store_part(st, records, rank_by="robust", h="h1"):
    st.upsert_part("p", "mesh", 1.0, 1.0)
    poses = [{"rotation": EYE3, "probability": 0.6}, {"rotation": EYE3, "probability": 0.4}]
    return st.replace_part("p", h, "paper", {}, poses, records, rank_by=rank_by)


def test_store_ranks_by_p_hold_then_xi_q05_within_each_pose(tmp_path):
    from db.store import Store

    recs = [_rec(0, 30.0, 0.5, 0.0, "a"), _rec(0, 10.0, 0.9, 2.0, "b"), _rec(0, 20.0, 0.9, 3.0, "c"),
            _rec(1, 5.0, 1.0, 1.0, "d"), _rec(1, 50.0, 0.2, 0.0, "e")]  # fmt: skip
    with Store(tmp_path / "g.db") as st:
        _store_part(st, recs)
        gs = st.grasps("p")
        assert [(g["stable_pose"], g["rank"], g["tag"]) for g in gs] == [
            (0, 1, "c"), (0, 2, "b"), (0, 3, "a"), (1, 1, "d"), (1, 2, "e")]  # fmt: skip
        assert gs[0]["robust"] == {"p_hold": 0.9, "p_hold_se": 0.01, "xi_q05_N": 3.0, "samples": 256}
        page = st.grasp_page("p", stable_pose=1)
        assert [r["tag"] for r in page["records"]] == ["d", "e"]
        _store_part(st, recs, rank_by="nominal", h="h2")
        assert [g["tag"] for g in st.grasps("p")] == ["a", "c", "b", "e", "d"]


@pytest.mark.parametrize(
    "robust, match",
    [
        ({"p_hold": 1.5, "p_hold_se": 0.0, "xi_q05_N": 1.0, "samples": 8}, "p: grasp 1: robust: p_hold in"),
        ({"p_hold": 0.5, "p_hold_se": 0.1, "xi_q05_N": float("nan"), "samples": 8}, "p: grasp 1: robust: "),
        ({"p_hold": 0.5, "p_hold_se": 0.1, "xi_q05_N": 1.0, "samples": 0}, "p: grasp 1: robust: samples"),
        ({"p_hold": 0.5, "xi_q05_N": 1.0, "samples": 8}, "p: grasp 1: robust: missing or bad field 'p_hold_se'"),
    ],
)
def test_bad_robust_fields_store_nothing(tmp_path, robust, match):
    from db.store import Store, StoreError

    with Store(tmp_path / "g.db") as st:
        _store_part(st, [_rec(0, 1.0, 0.5, 0.5, "old")])
        bad = [_rec(0, 2.0, 0.5, 0.5), dict(_rec(0, 3.0), robust=robust)]
        with pytest.raises(StoreError, match=re.escape(match)):
            _store_part(st, bad, h="h2")
        assert [g["tag"] for g in st.grasps("p")] == ["old"]  # nothing half-stored
        with pytest.raises(StoreError, match="rank_by"):
            _store_part(st, bad[:1], rank_by="best", h="h3")


def test_a_version_2_store_is_migrated_and_keeps_its_grasps(tmp_path):
    import json
    import sqlite3

    from db.store import MIGRATIONS, SCHEMA_VERSION, Store

    path = tmp_path / "old.db"
    con = sqlite3.connect(path)
    for script in MIGRATIONS[:2]:
        con.executescript(script)
    con.execute("PRAGMA user_version = 2")
    con.execute("INSERT INTO parts (id, source, mass_kg, friction, updated_at) VALUES ('p', 'mesh', 1, 1, 'now')")
    con.execute("INSERT INTO part_versions (part_id, inputs_hash, hand_model, params, created_at) VALUES ('p', 'h', 'hm', '{}', 'now')")  # fmt: skip
    con.execute("INSERT INTO stable_poses VALUES (1, 0, ?, 1.0)", (json.dumps(EYE3),))
    con.execute("INSERT INTO grasps (version_id, pose, rank, xi_N, margin_N, record) VALUES (1, 0, 1, 2.0, 1.0, ?)",
                (json.dumps(_rec(0, 2.0, tag="old")),))  # fmt: skip
    con.execute("UPDATE parts SET current_version = 1")
    con.commit()
    con.close()
    with Store(path) as st:
        assert SCHEMA_VERSION >= 3 and st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        (g,) = st.grasps("p")
        assert g["tag"] == "old" and "robust" not in g  # older records have no robust field
        _store_part(st, [_rec(0, 1.0, 0.7, 0.4, "new"), _rec(0, 9.0)], h="h2")  # a record without it ranks last
        assert [g["tag"] for g in st.grasps("p")] == ["new", ""]
        row = st.con.execute("SELECT p_hold, xi_q05_N FROM grasps ORDER BY rank").fetchall()
        assert [tuple(r) for r in row] == [(0.7, 0.4), (None, None)]
        assert st.integrity_check() == "ok"
