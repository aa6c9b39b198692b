"""db.store: schema and migrations, ranked reads, atomic replacement, crash safety, bad input.

The crash test really kills (SIGKILL) a process in the middle of a replacement transaction and
checks that the file is intact and the old grasp set is still the one served.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from db.store import MIGRATIONS, SCHEMA_VERSION, Store, StoreError

ROOT = Path(__file__).resolve().parent.parent
EYE3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _grasp(pose, xi, tag=""):
    return {"stable_pose": pose, "quality": {"margin_N": xi / 2, "xi_N": xi, "sigma": [2.0, 2.0, 2.0], "resist_min_N": xi * 3},
            "object_in_hand": {"position_m": [0.0, 0.3, 0.0], "rotation": EYE3}, "prismatic_m": [0.0, 0.0], "tag": tag}  # fmt: skip


def _fill(st, part="door-mirror-l", h="h1", xis=((0, 5.0), (0, 9.0), (1, 7.0), (0, 1.0)), tag="v1"):
    st.upsert_part(part, "mesh", 2.32, 2.86)
    poses = [{"rotation": EYE3, "probability": 0.6}, {"rotation": EYE3, "probability": 0.4}]
    return st.replace_part(part, h, "paper-nakashima", {"K": 8}, poses, [_grasp(p, x, tag) for p, x in xis])


def test_new_file_has_the_schema_wal_and_foreign_keys(tmp_path):
    path = tmp_path / "sub" / "g.db"
    with Store(path) as st:
        assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert st.con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert st.con.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        assert st.integrity_check() == "ok"
    with Store(path) as st:  # reopening migrates nothing and keeps the data
        assert st.parts() == []


def test_ranked_reads(tmp_path):
    with Store(tmp_path / "g.db") as st:
        _fill(st)
        (p,) = st.parts()
        assert p == {
            "id": "door-mirror-l",
            "source": "mesh",
            "mass_kg": 2.32,
            "friction": 2.86,
            "stable_poses": 2,
            "grasps": 4,
            "status": "ok",
            "covered_probability": 1.0,  # the stored poses' probabilities, 0.6 + 0.4
        }
        gs = st.grasps("door-mirror-l")
        assert [(g["stable_pose"], g["rank"], g["quality"]["xi_N"]) for g in gs] == [
            (0, 1, 9.0),
            (0, 2, 5.0),
            (0, 3, 1.0),
            (1, 1, 7.0),
        ]
        assert all(
            g["part_id"] == "door-mirror-l" and g["inputs_hash"] == "h1" and g["hand_model"] == "paper-nakashima"
            for g in gs
        )
        assert [g["rank"] for g in st.grasps("door-mirror-l", stable_pose=0, limit=2, offset=1)] == [2, 3]
        assert st.grasp(gs[0]["grasp_id"])["quality"]["xi_N"] == 9.0
        assert st.grasp(10**9) is None
        assert [s["probability"] for s in st.stable_poses("door-mirror-l")] == [0.6, 0.4]
        with pytest.raises(StoreError, match="no-such-part: unknown part"):
            st.grasps("no-such-part")


def test_replacement_swaps_the_whole_set_and_skips_unchanged(tmp_path):
    with Store(tmp_path / "g.db") as st:
        _fill(st, h="h1")
        assert st.has_version("door-mirror-l", "h1")
        _fill(st, h="h2", xis=((1, 3.0),), tag="v2")
        assert st.has_version("door-mirror-l", "h2") and not st.has_version("door-mirror-l", "h1")
        gs = st.grasps("door-mirror-l")
        assert [g["tag"] for g in gs] == ["v2"]
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 1  # the old version is gone
        assert st.con.execute("SELECT COUNT(*) FROM grasps").fetchone()[0] == 1
        _fill(st, h="h2", xis=((0, 4.0), (1, 2.0)), tag="v2b")  # the same hash again: replaced, not duplicated
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 1
        assert sorted(g["tag"] for g in st.grasps("door-mirror-l")) == ["v2b", "v2b"]
        assert st.integrity_check() == "ok"


def test_a_failing_replacement_changes_nothing(tmp_path):
    with Store(tmp_path / "g.db") as st:
        _fill(st)
        before = st.grasps("door-mirror-l")
        bad = [_grasp(0, 8.0), dict(_grasp(0, 6.0), extra={1, 2})]  # a set is not JSON: fails inside the transaction
        with pytest.raises(TypeError):
            st.replace_part("door-mirror-l", "h9", "paper-nakashima", {}, [{"rotation": EYE3, "probability": 1.0}], bad)
        assert st.grasps("door-mirror-l") == before
        assert st.has_version("door-mirror-l", "h1")
        assert st.integrity_check() == "ok"


_CHILD = r"""
import sys, time
sys.path.insert(0, {root!r})
import db.store as S
calls = []
real_now = S._now
def slow_now():
    calls.append(1)
    if len(calls) == 2:  # inside replace_part's transaction, after the version row is written
        print("IN_TX", flush=True)
        time.sleep(120)
    return real_now()
st = S.Store({path!r})
S._now = slow_now
poses = [{{"rotation": [[1,0,0],[0,1,0],[0,0,1]], "probability": 1.0}}]
grasps = [{{"stable_pose": 0, "quality": {{"margin_N": 1.0, "xi_N": float(k)}}, "tag": "new"}} for k in range(500)]
st.replace_part("door-mirror-l", "h-new", "paper-nakashima", {{}}, poses, grasps)
print("COMMITTED", flush=True)
"""


def test_kill_9_during_a_replacement_leaves_the_old_set(tmp_path):
    path = tmp_path / "g.db"
    with Store(path) as st:
        _fill(st)
        before = st.grasps("door-mirror-l")
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD.format(root=str(ROOT), path=str(path))], stdout=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == "IN_TX", line
        # A reader during the writer's open transaction sees the committed (old) set.
        with Store(path, readonly=True) as ro:
            assert ro.grasps("door-mirror-l") == before
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with Store(path) as st:
        assert st.integrity_check() == "ok"
        assert st.grasps("door-mirror-l") == before
        assert not st.has_version("door-mirror-l", "h-new")
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 1
        _fill(st, h="h3", tag="after")  # and the file takes the next write
        assert {g["tag"] for g in st.grasps("door-mirror-l")} == {"after"}


def test_unusable_files_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="not a graspdb database"):
        Store(junk)
    with pytest.raises(StoreError, match="no such database"):
        Store(tmp_path / "missing.db", readonly=True)
    newer = tmp_path / "newer.db"
    con = sqlite3.connect(newer)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.close()
    with pytest.raises(StoreError, match="newer than this graspdb"):
        Store(newer)


@pytest.mark.parametrize(
    "args, match",
    [
        (("Bad_ID", "mesh", 1.0, 1.0), "part ids"),
        (("door-mirror-l", "cad", 1.0, 1.0), "door-mirror-l: source"),
        (("door-mirror-l", "mesh", -1.0, 1.0), "door-mirror-l: mass_kg"),
        (("door-mirror-l", "mesh", 1.0, float("nan")), "door-mirror-l: friction"),
        (("door-mirror-l", "capture", 1.0, 1.0), "door-mirror-l: part_in_world: required"),
        (("door-mirror-l", "capture", 1.0, 1.0, [[1, 0], [0, 1]]), "door-mirror-l: part_in_world: expected"),
    ],
)
def test_bad_part_input_names_the_part_and_field(tmp_path, args, match):
    with Store(tmp_path / "g.db") as st:
        with pytest.raises(StoreError, match=match):
            st.upsert_part(*args)
        assert st.parts() == []


def test_bad_grasp_input_names_the_part(tmp_path):
    with Store(tmp_path / "g.db") as st:
        poses = [{"rotation": EYE3, "probability": 1.0}]
        with pytest.raises(StoreError, match="bracket-l: unknown part"):
            st.replace_part("bracket-l", "h", "hand", {}, poses, [_grasp(0, 1.0)])
        st.upsert_part("bracket-l", "mesh", 0.4, 0.8)
        with pytest.raises(StoreError, match="bracket-l: grasp 1: stable_pose 3"):
            st.replace_part("bracket-l", "h", "hand", {}, poses, [_grasp(0, 1.0), _grasp(3, 1.0)])
        with pytest.raises(StoreError, match="bracket-l: grasp 0: missing or bad field"):
            st.replace_part("bracket-l", "h", "hand", {}, poses, [{"stable_pose": 0}])
        with pytest.raises(StoreError, match="bracket-l: stable pose 0: rotation"):
            st.replace_part("bracket-l", "h", "hand", {}, [{"rotation": [[1, 2]], "probability": 1.0}], [])
        assert st.grasps("bracket-l") == []
        assert st.part("bracket-l")["status"] == "pending"
        json.dumps(st.parts())  # records are JSON-able


def test_geometry_candidates_and_history_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(8, 3)) * 0.05
    F = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    P, N = rng.normal(size=(20, 3)) * 0.05, np.tile([0.0, 0.0, 1.0], (20, 1))
    C, m = rng.normal(size=(5, 4, 3)) * 0.05, np.array([1.0, -np.inf, 3.0, 2.0, 0.5])
    with Store(tmp_path / "g.db") as st:
        st.upsert_part("bracket", "mesh", 1.0, 1.0)
        poses = [{"rotation": EYE3, "probability": 1.0}]
        g = dict(_grasp(0, 4.0), history=[["grid", 1.0], ["gradient (44)", 2.5]])
        st.replace_part("bracket", "h", "paper", {}, poses, [g, _grasp(0, 3.0)],
                        geometry={"kind": "mesh", "vertices": V, "faces": F, "points": P, "normals": N},
                        candidates={0: {"contacts_part_m": C, "margin_N": m}})  # fmt: skip
        geo = st.geometry("bracket")
        assert geo["kind"] == "mesh" and geo["faces"].tolist() == F.tolist()
        assert st.params("bracket") == {} and st.params("no-such-part") is None
        np.testing.assert_allclose(geo["vertices"], V, atol=1e-8)  # float32 storage: ~1e-9 m at 0.1 m
        np.testing.assert_allclose(geo["points"], P, atol=1e-8)
        c = st.candidates("bracket", 0)
        assert c["margin_N"].tolist()[:4] == [3.0, 2.0, 1.0, 0.5] and c["margin_N"][4] == -np.inf  # best first
        np.testing.assert_allclose(c["contacts_part_m"][0], C[2], atol=1e-8)
        best, second = st.grasps("bracket")
        assert "history" not in best and st.history(best["grasp_id"]) == [["grid", 1.0], ["gradient (44)", 2.5]]
        assert st.history(second["grasp_id"]) is None and st.candidates("bracket", 1) is None
        with pytest.raises(StoreError, match=r"bracket: geometry.faces: index out of range"):
            st.replace_part("bracket", "h2", "paper", {}, poses, [_grasp(0, 1.0)],
                            geometry={"kind": "mesh", "vertices": V, "faces": F + 10, "points": P, "normals": N})  # fmt: skip
        assert st.geometry("bracket")["vertices"].shape == (8, 3)  # the failed replacement changed nothing


def test_a_version_1_file_is_migrated_with_its_grasps(tmp_path):
    path = tmp_path / "old.db"
    con = sqlite3.connect(path)
    con.executescript(MIGRATIONS[0])
    con.execute("PRAGMA user_version = 1")
    con.execute("INSERT INTO parts (id, source, mass_kg, friction, updated_at) VALUES ('p', 'mesh', 1, 1, 'now')")
    con.execute(
        "INSERT INTO part_versions (part_id, inputs_hash, hand_model, params, created_at) VALUES ('p', 'h', 'hm', '{}', 'now')"
    )
    con.execute("INSERT INTO stable_poses VALUES (1, 0, ?, 1.0)", (json.dumps(EYE3),))
    con.execute("INSERT INTO grasps (version_id, pose, rank, xi_N, margin_N, record) VALUES (1, 0, 1, 2.0, 1.0, ?)",
                (json.dumps(_grasp(0, 2.0)),))  # fmt: skip
    con.execute("UPDATE parts SET current_version = 1")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="schema version 1, expected"):
        Store(path, readonly=True)
    with Store(path) as st:
        assert st.con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        (g,) = st.grasps("p")
        assert g["quality"]["xi_N"] == 2.0 and st.history(g["grasp_id"]) is None and st.geometry("p") is None
        assert st.integrity_check() == "ok"
