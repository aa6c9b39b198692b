"""pipeline.inspection: the .rrd recordings, read back with rerun's own reader and checked.

The one-pose box batch (tests/_shared_box.py, shared with tests/test_precompute.py) is
precomputed once; its recording is opened with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41: the
file's chunks as Arrow record batches) and the logged values are compared with the stored
records and with independent numpy: the force arrows are the stored forces at the contacts (c_h
= p + R c_m) times the drawing scale, the ellipsoid's half-sizes are d_min·σ (σ also from
numpy's SVD of G⁺A_e), each finger's links end at its contact (and start at its base), the
polyhedra hold the force and lie in the friction cone, the object area holds the centre of
mass, the history is the stored one. Also the CLI (inspect, errors, --spawn without a viewer,
precompute --rrd) and the run recording.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from rerun.chunk import RrdReader

import jaxgrasp as jg
from db.store import Store
from graspdb.cli import main
from pipeline import inspection as I
from pipeline.precompute import PrecomputeOptions
from tests._shared_box import MU, PART, box_batch

SCALE = I.FORCE_SCALE_M_PER_N


def read_rrd(path) -> dict:
    """{entity: {column: [values per row]}} of the recording store (rows of all chunks, by row)."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for c in RrdReader(path).stream().to_chunks():
        rb = c.to_record_batch()
        for name in rb.schema.names:
            if name in ("rerun.controls.RowId", "log_time"):
                continue
            out[c.entity_path][name].extend(rb.column(name).to_pylist())
    return out


def by_grasp(rrd: dict, entity: str, column: str) -> dict:
    """{grasp k: value} of a component logged on the ``grasp`` timeline."""
    e = rrd[entity]
    return dict(zip(e["grasp"], e[column]))


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    """The box precomputed once per session (tests/_shared_box.py: also used by
    tests/test_precompute.py); this module's own copy of the database."""
    d, _, _ = box_batch(tmp_path_factory, "cat")
    return d / "g.db"


@pytest.fixture(scope="module")
def rec(db, tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "box.rrd"
    r = I.write_part_recording(db, PART, out, top=3, max_candidates=50)
    with Store(db, readonly=True) as st:
        gs = I.select_grasps(st, PART, None, 3)
        hist = {g["grasp_id"]: st.history(g["grasp_id"]) for g in gs}
        cand = st.candidates(PART, gs[0]["stable_pose"])
    return {"info": r, "rrd": read_rrd(out), "path": out, "grasps": gs, "history": hist, "candidates": cand, "db": db}


def _pose(g):
    R = np.array(g["object_in_hand"]["rotation"])
    p = np.array(g["object_in_hand"]["position_m"])
    c_h = p + np.array([f["contact_part_m"] for f in g["fingers"]]) @ R.T
    n_h = np.array([f["normal_part"] for f in g["fingers"]]) @ R.T
    return R, p, c_h, n_h


P = f"/parts/{PART}"


def test_entities_blueprint_and_size(rec):
    rrd, info = rec["rrd"], rec["info"]
    want = {"hand", "hand/part", "hand/part/mesh", "hand/part/candidates", "hand/contacts", "hand/normals", "hand/forces",
            "hand/gravity", "hand/ellipsoid", "hand/fingers", "hand/capsules", "hand/object_area", "grasp", "xi_N"}  # fmt: skip
    want |= {f"hand/polyhedra/finger-{i}" for i in range(4)} | {f"history/V_N/grasp-{k}" for k in (1, 2, 3)}
    assert {f"{P}/{w}" for w in want} <= set(rrd)
    assert info["grasps"] == len(rec["grasps"]) == 3 and info["bytes"] < 1_000_000
    assert sorted(rrd[f"{P}/hand/forces"]["grasp"]) == [1, 2, 3]
    # The blueprint travels in the file: a 3-D view of the hand, time series of the history and ξ.
    views = {}
    reader = RrdReader(rec["path"])
    (bp,) = reader.blueprints()
    for c in reader.stream(store=bp).to_chunks():
        rb = c.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            views[rb.column("ViewBlueprint:space_origin").to_pylist()[0][0]] = rb.column(
                "ViewBlueprint:class_identifier"
            ).to_pylist()[0][0]
    assert views == {
        f"{P}/hand": "3D",
        f"{P}/history": "TimeSeries",
        f"{P}/xi_N": "TimeSeries",
        f"{P}/robust/xi_N": "BarChart",
        f"{P}/grasp": "TextDocument",
    }


def test_view_opens_on_the_part_with_polyhedra_and_ellipsoid_hidden(rec):
    """The 3-D view's blueprint: polyhedra and ellipsoid hidden (EntityBehavior visible=False),
    the eye looking at the centre of the part's bounding box (as placed by the best grasp) from
    outside it, at most a few part sizes away."""
    reader = RrdReader(rec["path"])
    (bp,) = reader.blueprints()
    hidden, eye = set(), {}
    for c in reader.stream(store=bp).to_chunks():
        rb = c.to_record_batch()
        if "EntityBehavior:visible" in rb.schema.names and rb.column("EntityBehavior:visible").to_pylist()[0] == [
            False
        ]:
            hidden.add(c.entity_path.split("/overrides", 1)[1].rsplit("/visualizers", 1)[0])
        if "EyeControls3D:look_target" in rb.schema.names:
            eye = {k: np.array(rb.column(f"EyeControls3D:{k}").to_pylist()[0][0]) for k in ("look_target", "position")}
    assert hidden == {f"{P}/hand/{e}" for e in ("polyhedra", "ellipsoid", "part/candidates", "capsules")}
    with Store(rec["db"], readonly=True) as st:
        V = st.geometry(PART)["vertices"]
    R, p, _, _ = _pose(rec["grasps"][0])
    Vh = p + V @ R.T
    lo, hi = Vh.min(axis=0), Vh.max(axis=0)
    np.testing.assert_allclose(eye["look_target"], 0.5 * (lo + hi), atol=1e-6)
    d = np.linalg.norm(eye["position"] - eye["look_target"])
    size = np.linalg.norm(hi - lo)
    assert 0.5 * size < d < 3 * size
    assert eye["position"][1] < eye["look_target"][1]  # from above (Y_h points down)


def test_robust_samples_are_the_stored_metric(rec):
    """Per grasp: the holding and failing sample contacts (4 per sample) add up to the samples,
    the holding share is the stored P(hold), and the ξ histogram counts every sample once."""
    rrd = rec["rrd"]
    hold = by_grasp(rrd, f"{P}/hand/robust/holding", "Points3D:positions")
    fail = by_grasp(rrd, f"{P}/hand/robust/failing", "Points3D:positions")
    hist = by_grasp(rrd, f"{P}/robust/xi_N", "BarChart:values")
    for k, g in enumerate(rec["grasps"], start=1):
        rb = g["robust"]
        n_hold, n_fail = len(hold[k] or []), len(fail[k] or [])
        assert n_hold % 4 == 0 and n_fail % 4 == 0 and (n_hold + n_fail) // 4 == rb["samples"]
        assert n_hold / 4 / rb["samples"] == pytest.approx(rb["p_hold"], abs=1e-12)
        counts = np.asarray(hist[k][0]["buffer"])  # a tensor: {"shape", "names", "buffer"}
        assert len(counts) == I.XI_BINS_N and counts.sum() == rb["samples"]
        assert counts[0] >= n_fail // 4  # a sample that does not hold counts as 0 N


def test_arrows_are_the_stored_forces_at_the_contacts(rec):
    rrd = rec["rrd"]
    origins = by_grasp(rrd, f"{P}/hand/forces", "Arrows3D:origins")
    vectors = by_grasp(rrd, f"{P}/hand/forces", "Arrows3D:vectors")
    contacts = by_grasp(rrd, f"{P}/hand/contacts", "Points3D:positions")
    normals = by_grasp(rrd, f"{P}/hand/normals", "Arrows3D:vectors")
    tf_t = by_grasp(rrd, f"{P}/hand/part", "Transform3D:translation")
    tf_m = by_grasp(rrd, f"{P}/hand/part", "Transform3D:mat3x3")
    for k, g in enumerate(rec["grasps"], start=1):
        R, p, c_h, n_h = _pose(g)
        f = np.array([fi["force_hand_N"] for fi in g["fingers"]])
        assert np.abs(f).max() > 1.0  # a grasp that holds something
        np.testing.assert_allclose(vectors[k], f * SCALE, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(origins[k], c_h, atol=1e-7)
        np.testing.assert_allclose(contacts[k], c_h, atol=1e-7)
        np.testing.assert_allclose(normals[k], n_h * I.NORMAL_LENGTH_M, atol=1e-8)
        np.testing.assert_allclose(tf_t[k][0], p, atol=1e-7)
        np.testing.assert_allclose(
            np.reshape(tf_m[k][0], (3, 3), order="F"), R, atol=1e-7
        )  # rerun's Mat3x3 is column-major


def test_ellipsoid_half_sizes_are_dmin_sigma(rec):
    rrd = rec["rrd"]
    half = by_grasp(rrd, f"{P}/hand/ellipsoid", "Ellipsoids3D:half_sizes")
    centres = by_grasp(rrd, f"{P}/hand/ellipsoid", "Ellipsoids3D:centers")
    quats = by_grasp(rrd, f"{P}/hand/ellipsoid", "Ellipsoids3D:quaternions")
    grav = by_grasp(rrd, f"{P}/hand/gravity", "Arrows3D:vectors")
    from scipy.spatial.transform import Rotation

    for k, g in enumerate(rec["grasps"], start=1):
        _, p, c_h, _ = _pose(g)
        q = g["quality"]
        np.testing.assert_allclose(half[k][0], q["margin_N"] * np.array(q["sigma"]) * SCALE, rtol=1e-6)
        np.testing.assert_allclose(centres[k][0], p, atol=1e-7)
        np.testing.assert_allclose(grav[k][0], np.array(g["gravity_hand_N"]) * SCALE, rtol=1e-6)
        # Independently: numpy's SVD of G(p)⁺ A_e gives σ and the axes U.
        A_e, _ = jg.equilibrium(c_h, p, np.zeros(3))
        W = np.linalg.pinv(np.asarray(jg.grasp_map(p))) @ np.asarray(A_e)
        U, s, _ = np.linalg.svd(W)
        np.testing.assert_allclose(s, q["sigma"], rtol=1e-9)
        axes = Rotation.from_quat(quats[k][0]).as_matrix()  # columns: the drawn half-size axes
        np.testing.assert_allclose(np.abs(np.einsum("ij,ij->j", axes, U)), 1.0, atol=1e-5)


def test_finger_links_end_at_the_contacts(rec):
    rrd = rec["rrd"]
    hand = jg.paper_hand()
    strips = by_grasp(rrd, f"{P}/hand/fingers", "LineStrips3D:strips")
    for k, g in enumerate(rec["grasps"], start=1):
        _, _, c_h, _ = _pose(g)
        assert len(strips[k]) == 4
        for i, s in enumerate(strips[k]):
            s = np.array(s)
            q = np.array(g["fingers"][i]["joints"])
            np.testing.assert_allclose(s[-1], c_h[i], atol=1e-6)  # the pad at the contact
            np.testing.assert_allclose(s[0], np.asarray(hand.p_h_i0[i]), atol=1e-7)  # from the finger's base
            np.testing.assert_allclose(s[-1], np.asarray(jg.kinematics.finger_fk_hand(hand, i, q)), atol=1e-6)
            np.testing.assert_allclose(np.linalg.norm(s[1] - s[0]), abs(q[0]), atol=1e-7)  # the q1 slide
            np.testing.assert_allclose(np.linalg.norm(s[2] - s[1]), abs(float(hand.z12[i])), atol=1e-7)


def test_capsules_are_the_links_and_clear(rec):
    """The 16 link capsules per grasp: lengths and radii of the hand's capsules at the stored
    joints; none red (every stored grasp clears the part and the floor by the margin)."""
    rrd = rec["rrd"]
    hand = jg.paper_hand()
    lengths = by_grasp(rrd, f"{P}/hand/capsules", "Capsules3D:lengths")
    radii = by_grasp(rrd, f"{P}/hand/capsules", "Capsules3D:radii")
    colors = by_grasp(rrd, f"{P}/hand/capsules", "Capsules3D:colors")
    for k, g in enumerate(rec["grasps"], start=1):
        assert g["clearance_m"] >= PrecomputeOptions().clearance_margin_m
        want = []
        for i in range(4):
            L = np.asarray(jg.finger_links(hand, i, np.array(g["fingers"][i]["joints"])))
            want += np.linalg.norm(L[2:6] - L[1:5], axis=1).tolist()
        np.testing.assert_allclose(lengths[k], want, atol=1e-6)
        np.testing.assert_allclose(radii[k], np.asarray(hand.link_radius).reshape(-1), atol=1e-7)
        red = np.uint32(0xFF00006E)  # rgba (255, 0, 0, 110)
        assert red not in np.asarray(colors[k], np.uint32)


def test_polyhedra_hold_the_force_within_the_friction_cone(rec):
    from scipy.spatial import ConvexHull

    rrd = rec["rrd"]
    for k, g in enumerate(rec["grasps"], start=1):
        _, _, c_h, n_h = _pose(g)
        for i in range(4):
            V = np.array(by_grasp(rrd, f"{P}/hand/polyhedra/finger-{i}", "Mesh3D:vertex_positions")[k])
            F = (V - c_h[i]) / SCALE  # force space [N]
            f = np.array(g["fingers"][i]["force_hand_N"])
            hull = ConvexHull(F)
            assert np.all(hull.equations[:, :3] @ f + hull.equations[:, 3] < 0)  # the optimal force strictly inside
            assert np.min(np.linalg.norm(F, axis=1)) < 1e-3  # the cone's apex f = 0 is a vertex
            fn = F @ n_h[i]
            ft = np.linalg.norm(F - fn[:, None] * n_h[i], axis=1)
            assert np.all(ft <= MU * fn + 1e-3)  # every vertex inside the (inscribed) friction cone
            assert np.max(fn) > np.linalg.norm(f)  # capped above the force, by the joint limits


def test_candidates_history_xi_and_object_area(rec):
    rrd, gs = rec["rrd"], rec["grasps"]
    cand = rec["candidates"]
    pos = np.array(by_grasp(rrd, f"{P}/hand/part/candidates", "Points3D:positions")[1])
    col = np.array(by_grasp(rrd, f"{P}/hand/part/candidates", "Points3D:colors")[1], dtype=np.uint64)
    n = min(50, len(cand["margin_N"]))
    np.testing.assert_allclose(
        pos, cand["contacts_part_m"][:n].reshape(-1, 3), atol=1e-7
    )  # in Σ_m, under the part's transform
    assert col[0] == (253 << 24 | 231 << 16 | 37 << 8 | 255)  # best first: the top of the colour map (RGBA packed)
    xi = by_grasp(rrd, f"{P}/xi_N", "Scalars:scalars")
    assert [xi[k][0] for k in (1, 2, 3)] == [g["quality"]["xi_N"] for g in gs]
    assert xi[1][0] >= xi[2][0] >= xi[3][0]
    for k, g in enumerate(gs, start=1):
        e = rrd[f"{P}/history/V_N/grasp-{k}"]
        hist = rec["history"][g["grasp_id"]]
        order = np.argsort(e["iteration"])
        assert [e["Scalars:scalars"][j][0] for j in order] == [v for _, v in hist]
        assert hist[0][0] == "grid" and len(hist) >= 2
        # The object-area outline lies in the plane of the centre of mass and encloses it.
        _, p, _, _ = _pose(g)
        segs = np.array(by_grasp(rrd, f"{P}/hand/object_area", "LineStrips3D:strips")[k])
        assert segs.shape[1:] == (2, 3) and len(segs) >= 4
        np.testing.assert_allclose(segs[..., 1], p[1], atol=1e-7)
        a, b = segs[:, 0, [0, 2]], segs[:, 1, [0, 2]]
        x, z = p[0] + 1e-5, p[2] + 1.3e-5  # off the raster lines
        cross = ((a[:, 1] > z) != (b[:, 1] > z)) & (
            x < a[:, 0] + (z - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(b[:, 1] != a[:, 1], b[:, 1] - a[:, 1], 1)
        )
        assert cross.sum() % 2 == 1


def test_cli_inspect_and_its_errors(db, tmp_path, capsys, monkeypatch):
    out = tmp_path / "x.rrd"
    assert main(["inspect", "--db", str(db), PART, "--top", "3", "--stable-pose", "0", "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out and out.stat().st_size > 0
    assert sorted(read_rrd(out)[f"{P}/hand/forces"]["grasp"]) == [1, 2, 3]
    cases = [
        (["no-such-part"], "graspdb: error: no-such-part: unknown part"),
        ([PART, "--top", "0"], "graspdb: error: --top: must be >= 1, got 0"),
        ([PART, "--stable-pose", "7"], f"graspdb: error: {PART}: --stable-pose 7: no such stable pose (stored: [0])"),
    ]
    for args, msg in cases:
        assert main(["inspect", "--db", str(db), *args, "--out", str(tmp_path / "y.rrd")]) == 2
        assert capsys.readouterr().err.strip() == msg
    assert not (tmp_path / "y.rrd").exists()
    import shutil

    shutil.copy(db, tmp_path / "e.db")
    with Store(tmp_path / "e.db") as st:
        st.upsert_part("empty-part", "mesh", 1.0, 1.0)
    assert main(["inspect", "--db", str(tmp_path / "e.db"), "empty-part", "--out", str(tmp_path / "y.rrd")]) == 2
    assert capsys.readouterr().err.strip() == "graspdb: error: empty-part: no grasps stored"
    assert main(["inspect", "--db", str(tmp_path / "missing.db"), PART, "--out", str(tmp_path / "y.rrd")]) == 2
    assert "missing.db" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["inspect", "--db", str(db), PART, "--out", str(tmp_path / "z.rrd"), "--spawn"]) == 2
    err = capsys.readouterr().err
    assert not (tmp_path / "z.rrd").exists()  # refused before any work
    assert err.startswith("graspdb: error: --spawn: no") and "z.rrd" in err and "Traceback" not in err


def test_run_recording_and_precompute_rrd(db, tmp_path, capsys, monkeypatch):
    with Store(db, readonly=True) as st:
        xi = [g["quality"]["xi_N"] for g in I.select_grasps(st, PART, None, None)]
    # precompute --rrd: the run itself is the fixture's (stubbed here), its recording is real.
    import pipeline.precompute as pre

    monkeypatch.setattr(
        pre, "precompute", lambda *a, **k: {"parts": [{"part": PART, "status": "ok"}], "failed": 0, "seconds": 0.0}
    )
    out = tmp_path / "run.rrd"
    assert main(["precompute", "catalog.yaml", "--db", str(db), "--rrd", str(out)]) == 0
    assert f"recording of the run: {out}" in capsys.readouterr().out
    rrd = read_rrd(out)
    (bars,) = rrd["/run/xi_best_N"]["BarChart:values"]  # static: one row, a tensor of one bar per part
    assert bars[0]["shape"] == [1] and bars[0]["buffer"] == [xi[0]]
    dist = rrd[f"/run/xi_N/{PART}"]
    assert [dist["Scalars:scalars"][j][0] for j in np.argsort(dist["grasp"])] == xi
    assert f"{P}/hand/forces" in rrd and PART in rrd["/run/parts"]["TextDocument:text"][0][0]


def test_recording_is_headless_without_telemetry(tmp_path):
    """Writing a recording starts no viewer and no analytics: with a fresh HOME nothing of
    rerun's (analytics config or pending events) appears, and the file holds the data."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "DISPLAY", "WAYLAND_DISPLAY", "TELEMETRY_ENABLED")}
    env.update(
        HOME=str(home),
        XDG_CONFIG_HOME=str(home / ".config"),
        XDG_DATA_HOME=str(home / ".local/share"),
        PYTHONPATH=str(root),
    )
    code = (
        "import sys, os; from pipeline import inspection as I; rr, _ = I._rr(); rec = I._open(sys.argv[1], ['x'], run=True); "
        "rec.log('run/xi_best_N', rr.BarChart([1.0, 2.0]), static=True); rec.flush(); rec.disconnect(); "
        "print(os.environ['TELEMETRY_ENABLED'])"
    )
    out = tmp_path / "h.rrd"
    r = subprocess.run(
        [sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "false"
    assert list(home.rglob("*")) == []
    assert read_rrd(out)["/run/xi_best_N"]["BarChart:values"][0][0]["buffer"] == [1.0, 2.0]


def test_rerun_cli_verifies_the_recording(rec, tmp_path):
    """rerun's own command line loads and interprets the file (``rerun rrd verify``); its
    analytics kept away from the user's home (CI=1, a scratch HOME)."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("rerun")
    exe = str(exe) if exe.exists() else shutil.which("rerun")
    if not exe:
        pytest.skip("no rerun executable installed beside the SDK")
    home = tmp_path / "home"
    env = dict(
        os.environ,
        CI="1",
        HOME=str(home),
        XDG_CONFIG_HOME=str(home / ".config"),
        XDG_DATA_HOME=str(home / ".local/share"),
    )
    r = subprocess.run(
        [exe, "rrd", "verify", str(rec["path"])], env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 0 and "verified without error" in r.stdout + r.stderr, r.stdout + r.stderr
