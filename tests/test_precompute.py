"""pipeline.precompute end to end on a small catalog: stored grasps checked independently.

The checks use only the stored records, numpy and the box's geometry: forces balance the
stored gravity (forces and moments), lie in the friction cone |f_t| <= μ f_n, joint torques
within the hand's limits, contacts on the box surface with the face normals, ξ = d_min·min σ,
ranks by ξ. Also: unchanged parts are skipped, a bad part is reported and the rest kept.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh
from reference import numpy_ellipsoid

import jaxgrasp as jg
from db.store import Store
from graspdb.cli import main
from pipeline.precompute import precompute
from tests._shared_box import BOX_MM, box_batch
from tests._shared_box import options as _box_options

OPT = _box_options()  # max_poses=1, yaws=(0.0,), n_candidates=800: the shared batch's options


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """The box and a part with a missing mesh, precomputed once per session (tests/_shared_box.py);
    this module's own copy of the folder, since a test here reruns the batch on it."""
    return box_batch(tmp_path_factory, "cat")


def test_bad_part_reported_rest_kept(batch):
    d, summary, log = batch
    assert summary["failed"] == 1
    assert "broken" in log and "missing.stl" in log and "Traceback" not in log
    bar = [ln for ln in log.splitlines() if ln.strip().startswith("[#")]
    assert len(bar) == 1 and "1/1 parts" in bar[0] and "grasps evaluated/s" in bar[0] and "done in" in bar[0]
    with Store(d / "g.db") as st:
        (p,) = st.parts()
        assert p["id"] == "box-part" and p["status"] == "ok" and p["grasps"] > 0 and p["stable_poses"] == 1


def test_an_empty_pose_is_tried_again_at_the_fallback_yaws(batch, monkeypatch):
    """A stable pose that keeps no grasp at the batch's yaws is tried at its fallback yaws, and
    what that finds is stored for the pose (the first attempt is made empty here)."""
    import dataclasses

    from jaxgrasp.synthesis import rot_y
    from pipeline import candidates as C
    from pipeline import precompute as P
    from pipeline.catalog import load_catalog

    d, _, _ = batch
    spec = next(s for s in load_catalog(d / "catalog.yaml").parts if s.id == "box-part")
    opt = dataclasses.replace(OPT, fallback_yaws=(0.0, np.pi / 2))  # 0 is the batch's: only 90° is new
    calls, real = [], P._pose_attempt

    def spy(*args):
        calls.append(list(args[-1]))
        recs, gopt, evs, found, ne = real(*args)
        return ([], [], evs, 0, ne) if len(calls) == 1 else (recs, gopt, evs, found, ne)

    monkeypatch.setattr(P, "_pose_attempt", spy)
    stats: list = []
    part, _, records, _, _ = P._part_grasps(jg.paper_hand(), spec, opt, stats)
    assert calls == [[0.0], [np.pi / 2]]
    assert records and {r["stable_pose"] for r in records} == {0}
    R_wm = part.poses[0][0]
    want = rot_y(np.pi / 2) @ C.R_HW @ R_wm  # the grasps' approach: the part turned by 90°
    for r in records:
        np.testing.assert_allclose(r["object_in_hand"]["rotation"], want, atol=1e-12)
    assert next(x for x in stats if x.get("pose") == 0)["fallback_yaws"] == 1


def test_geometry_candidates_and_history_are_stored(batch):
    d, _, _ = batch
    half = np.array(BOX_MM) * 1e-3 / 2
    with Store(d / "g.db") as st:
        geo = st.geometry("box-part")
        cand = st.candidates("box-part", 0)
        gs = st.grasps("box-part")
        hist = st.history(gs[0]["grasp_id"])
    assert geo["kind"] == "mesh" and len(geo["faces"]) == 12
    np.testing.assert_allclose(
        np.abs(geo["vertices"]), np.broadcast_to(half, (8, 3)), atol=1e-7
    )  # centred: Σ_m at the COM
    assert len(geo["points"]) == OPT.n_points and np.allclose(np.linalg.norm(geo["normals"], axis=1), 1.0, atol=1e-6)
    C, m = cand["contacts_part_m"], cand["margin_N"]
    assert C.shape[1:] == (4, 3) and 0 < len(C) <= 1000 and np.all(np.diff(m[np.isfinite(m)]) <= 0)
    assert np.allclose(np.max(np.abs(C) / half, axis=-1), 1.0, atol=1e-5)  # every candidate contact on the box surface
    assert m[0] <= gs[0]["quality"]["margin_N"] + 1e-9  # the synthesis does not end below its best start
    assert hist[0][0] == "grid" and hist[-1][1] == pytest.approx(max(g["quality"]["margin_N"] for g in gs), rel=1e-6)


def test_stored_grasps_hold_independently(batch):
    d, _, _ = batch
    hand = jg.paper_hand()
    tau_max = np.asarray(hand.tau_max)
    half = np.array(BOX_MM) * 1e-3 / 2
    with Store(d / "g.db") as st:
        gs = st.grasps("box-part")
    assert gs
    for g in gs:
        R = np.array(g["object_in_hand"]["rotation"])
        p = np.array(g["object_in_hand"]["position_m"])
        mg = np.array(g["gravity_hand_N"])
        assert np.allclose(mg, [0.0, 0.5 * 9.81, 0.0])
        c_m = np.array([f["contact_part_m"] for f in g["fingers"]])
        n_m = np.array([f["normal_part"] for f in g["fingers"]])
        f_h = np.array([f["force_hand_N"] for f in g["fingers"]])
        c_h = p + c_m @ R.T
        n_h = n_m @ R.T
        scale = 1.0 + np.abs(f_h).max()
        assert np.abs(f_h.sum(axis=0) + mg).max() <= 1e-6 * scale
        assert np.abs(np.cross(c_h - p, f_h).sum(axis=0)).max() <= 1e-6 * scale
        fn = np.einsum("ij,ij->i", f_h, n_h)
        ft = np.linalg.norm(f_h - fn[:, None] * n_h, axis=1)
        assert np.all(fn > 0) and np.all(ft <= 1.0 * fn + 1e-9)
        tau = np.array([f["torques_Nm"] for f in g["fingers"]])
        assert np.all(np.abs(tau) <= tau_max + 1e-9)
        # On the box: each contact on a face, its normal that face's inward normal.
        k = np.argmax(np.abs(n_m), axis=1)
        r = np.arange(4)
        assert np.allclose(np.abs(c_m[r, k]), half[k], atol=1e-9)
        assert np.allclose(np.abs(n_m[r, k]), 1.0, atol=1e-9) and np.all(n_m[r, k] * c_m[r, k] < 0)
        q = g["quality"]
        # ξ = d_min·min σ with σ recomputed from the stored geometry (numpy pinv + SVD)
        sigma, _, xi = numpy_ellipsoid(c_h, p, q["margin_N"])
        np.testing.assert_allclose(q["sigma"], sigma, rtol=1e-9)
        assert q["xi_N"] == pytest.approx(xi, rel=1e-9)
    # The robust order (issue 17): P(hold) descending, then xi_q05 descending, then ξ.
    key = [(-g["robust"]["p_hold"], -g["robust"]["xi_q05_N"], -g["quality"]["xi_N"]) for g in gs]
    assert key == sorted(key) and [g["rank"] for g in gs] == list(range(1, len(gs) + 1))
    assert all(0 <= g["robust"]["p_hold"] <= 1 and g["robust"]["samples"] >= 1 for g in gs)


def test_unchanged_parts_are_skipped_and_cli_reads(batch, capsys):
    d, _, _ = batch
    with Store(d / "g.db") as st:
        before = st.grasps("box-part")
    out = io.StringIO()
    summary = precompute(d / "catalog.yaml", d / "g.db", OPT, out=out)
    assert "box-part: unchanged, skipped" in out.getvalue()
    with Store(d / "g.db") as st:
        assert st.grasps("box-part") == before
    assert main(["grasps", "--db", str(d / "g.db"), "box-part", "--top", "2", "--json"]) == 0
    top = json.loads(capsys.readouterr().out)
    assert [g["rank"] for g in top] == list(range(1, min(2, len(before)) + 1))
    assert main(["grasps", "--db", str(d / "g.db"), "no-such-part"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "graspdb: error: no-such-part: unknown part"
    assert main(["parts", "--db", str(d / "missing.db")]) == 2
    assert summary["failed"] == 1


_RUN = r"""
import sys
sys.path.insert(0, {root!r})
from jaxgrasp._jax import enable_compilation_cache
enable_compilation_cache()  # $GRASPDB_JAX_CACHE: the tests' cache (tests/conftest.py), no recompilation
from pipeline.precompute import PrecomputeOptions, precompute
precompute({cat!r}, {db!r}, PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=800))
"""


def test_kill_9_during_a_run_then_rerun_completes(tmp_path):
    """A run is killed (SIGKILL) after its first part is committed, while it works on the
    second; the rerun skips the first, finishes the second; the file is intact and no part
    holds a partial or duplicated set."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    for name, dims in (("a", (100.0, 60.0, 150.0)), ("b", (110.0, 70.0, 140.0))):
        trimesh.creation.box(dims).export(tmp_path / f"{name}.stl")
    cat = tmp_path / "catalog.yaml"
    cat.write_text("parts:\n  - {id: part-a, mesh: a.stl, unit: mm, mass_kg: 0.5, friction: 1.0}\n"
                   "  - {id: part-b, mesh: b.stl, unit: mm, mass_kg: 0.6, friction: 1.0}\n")  # fmt: skip
    db = tmp_path / "g.db"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-c", _RUN.format(root=str(root), cat=str(cat), db=str(db))],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)  # fmt: skip
    try:
        for line in proc.stdout:
            if line.startswith("[1/2] part-a:"):
                break
        os.kill(proc.pid, signal.SIGKILL)  # part-b is in progress
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with Store(db) as st:
        assert st.integrity_check() == "ok"
        got = {p["id"]: p for p in st.parts()}
        assert got["part-a"]["status"] == "ok" and got["part-a"]["grasps"] > 0
        assert "part-b" not in got or got["part-b"]["grasps"] == 0
        a_before = st.grasps("part-a")
    out = io.StringIO()
    summary = precompute(cat, db, OPT, out=out)
    assert summary["failed"] == 0
    assert "part-a: unchanged, skipped" in out.getvalue()
    with Store(db) as st:
        assert st.integrity_check() == "ok"
        assert st.grasps("part-a") == a_before
        for pid in ("part-a", "part-b"):
            gs = st.grasps(pid)
            assert gs and [g["rank"] for g in gs] == list(range(1, len(gs) + 1))
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 2
