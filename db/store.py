"""The grasp store: SQLite schema, migrations, and the atomic reads and writes of ranked grasps.

The batch writes a part's grasps while the service and the command line read them; the store
makes each write all-or-nothing and each read consistent, on one SQLite file.

One file per database, opened in WAL mode with foreign keys on. The schema version lives in
``PRAGMA user_version``; :data:`MIGRATIONS` are applied in order, each in its own transaction,
so an old file is brought forward when it is opened for writing (a read-only open refuses it)
and a new one is created from scratch.

Model (docs/contracts.md, "Database"):

* ``parts``: one row per part type (``id`` from the catalog, ``source`` mesh | capture, mass,
  friction, ``part_in_world`` for captures) and a pointer to its *current* version;
* ``part_versions``: one row per distinct input (``inputs_hash`` covers the part's files, the
  hand model, the parameters and the code version), with its stable poses;
* ``grasps``: the ranked grasps of a version and stable pose, each stored as its JSON record,
  with its optimization history beside it (schema 2);
* ``part_geometry`` and ``candidates`` (schema 2): a version's mesh or cloud and the evaluated
  contact candidates per pose, as npz blobs (inspection, localization);
* ``runs``: precompute runs and their progress.

A part's grasp set is replaced by :meth:`Store.replace_part` in **one transaction**: the new
version, its poses and grasps are written and the part's pointer moves to it, or nothing
happens. Readers (WAL) see the old set or the new one, never a mix. :meth:`Store.has_version`
lets a batch skip unchanged parts.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import os
import sqlite3
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 5

#: Migration k brings user_version k-1 to k.
MIGRATIONS: list[str] = [
    """
    CREATE TABLE parts (
        id TEXT PRIMARY KEY CHECK (id GLOB '[a-z0-9]*' AND id NOT GLOB '*[^a-z0-9-]*'),
        source TEXT NOT NULL CHECK (source IN ('mesh', 'capture')),
        mass_kg REAL NOT NULL CHECK (mass_kg > 0),
        friction REAL NOT NULL CHECK (friction > 0),
        part_in_world TEXT,                       -- JSON 4x4 (world from part frame), captures only
        status TEXT NOT NULL DEFAULT 'pending',   -- pending | ok | failed
        message TEXT NOT NULL DEFAULT '',
        current_version INTEGER REFERENCES part_versions(id) ON DELETE SET NULL,
        updated_at TEXT NOT NULL
    );
    CREATE TABLE part_versions (
        id INTEGER PRIMARY KEY,
        part_id TEXT NOT NULL REFERENCES parts(id) ON DELETE CASCADE,
        inputs_hash TEXT NOT NULL,
        hand_model TEXT NOT NULL,
        params TEXT NOT NULL,                     -- JSON
        created_at TEXT NOT NULL,
        UNIQUE (part_id, inputs_hash)
    );
    CREATE TABLE stable_poses (
        version_id INTEGER NOT NULL REFERENCES part_versions(id) ON DELETE CASCADE,
        pose INTEGER NOT NULL CHECK (pose >= 0),
        rotation TEXT NOT NULL,                   -- JSON 3x3, hand-independent resting pose
        probability REAL NOT NULL CHECK (probability >= 0 AND probability <= 1),
        PRIMARY KEY (version_id, pose)
    );
    CREATE TABLE grasps (
        id INTEGER PRIMARY KEY,
        version_id INTEGER NOT NULL,
        pose INTEGER NOT NULL,
        rank INTEGER NOT NULL CHECK (rank >= 1),
        xi_N REAL NOT NULL,
        margin_N REAL NOT NULL,
        record TEXT NOT NULL,                     -- JSON grasp record (docs/contracts.md)
        FOREIGN KEY (version_id, pose) REFERENCES stable_poses(version_id, pose) ON DELETE CASCADE,
        UNIQUE (version_id, pose, rank)
    );
    CREATE INDEX grasps_by_version ON grasps(version_id, pose, rank);
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        catalog TEXT NOT NULL,
        status TEXT NOT NULL DEFAULT 'running',   -- running | done | failed (| cancelled: RUN_STATUSES)
        parts_total INTEGER NOT NULL DEFAULT 0,
        parts_done INTEGER NOT NULL DEFAULT 0,
        parts_failed INTEGER NOT NULL DEFAULT 0,
        started_at TEXT NOT NULL,
        finished_at TEXT
    );
    """,
    # 2: what inspection and localization need beside the records: the part's geometry, the
    # evaluated contact candidates per pose, and each grasp's optimization history.
    """
    CREATE TABLE part_geometry (
        version_id INTEGER PRIMARY KEY REFERENCES part_versions(id) ON DELETE CASCADE,
        kind TEXT NOT NULL CHECK (kind IN ('mesh', 'cloud')),
        data BLOB NOT NULL                        -- npz: vertices, faces, points, normals (Σ_m, m)
    );
    CREATE TABLE candidates (
        version_id INTEGER NOT NULL,
        pose INTEGER NOT NULL,
        data BLOB NOT NULL,                       -- npz: contacts_part_m (C,4,3), margin_N (C,)
        FOREIGN KEY (version_id, pose) REFERENCES stable_poses(version_id, pose) ON DELETE CASCADE,
        PRIMARY KEY (version_id, pose)
    );
    ALTER TABLE grasps ADD COLUMN history TEXT;  -- JSON [[stage, V_N], ...] or NULL
    """,
    # 3: the robust metric (jaxgrasp.robust) of each grasp, the default order of a pose's grasps.
    """
    ALTER TABLE grasps ADD COLUMN p_hold REAL CHECK (p_hold IS NULL OR (p_hold >= 0 AND p_hold <= 1));
    ALTER TABLE grasps ADD COLUMN xi_q05_N REAL;
    """,
    # 4: where the mass properties come from: 'solid' (a closed mesh), 'estimated' (an open mesh
    # or a capture: the centre of mass of the convex hull or the catalog's com_m); NULL: unknown.
    """
    ALTER TABLE parts ADD COLUMN mass_properties TEXT CHECK (mass_properties IN ('solid', 'estimated'));
    """,
    # 5: the rotations of Σ_m under which a stored stable pose's symmetric twins (merged into it,
    # their probability added) look the same: JSON [3x3, ...]; NULL: none.
    """
    ALTER TABLE stable_poses ADD COLUMN symmetries TEXT;
    """,
]

#: A run's states; 'cancelled': stopped through the service (DELETE/cancel), its last part not stored.
RUN_STATUSES = ("running", "done", "failed", "cancelled")

RANKINGS = ("robust", "nominal")  #: orders of a pose's grasps: P(hold) then ξ_q05, or ξ


def _robust_of(part_id: str, k: int, g: dict):
    """(p_hold, xi_q05_N) of a record's "robust" field, checked; None when it has none."""
    r = g.get("robust")
    if r is None:
        return None
    try:
        p, x, n = float(r["p_hold"]), float(r["xi_q05_N"]), r["samples"]
        se = float(r["p_hold_se"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StoreError(f"{part_id}: grasp {k}: robust: missing or bad field {exc}") from None
    if not (0.0 <= p <= 1.0) or not (se == se and se >= 0) or x != x or abs(x) == float("inf"):
        raise StoreError(
            f"{part_id}: grasp {k}: robust: p_hold in [0, 1], p_hold_se >= 0 and a finite xi_q05_N required"
        )
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise StoreError(f"{part_id}: grasp {k}: robust: samples must be an integer >= 1, got {n!r}")
    return p, x


#: Arrays of a part's geometry blob, all in Σ_m [m]; faces is (0, 3) for a cloud.
GEOMETRY_ARRAYS = ("vertices", "faces", "points", "normals")


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class StoreError(ValueError):
    """Bad input to the store (names the part or field), or a database it cannot use."""


class Store:
    """A grasp database file. Use as a context manager or call :meth:`close`.

    path : the SQLite file (created with its folder if missing). ``readonly=True`` opens an
    existing file for reading only (the service), and refuses a file whose schema is newer
    than this code's.
    """

    def __init__(self, path: str | os.PathLike, readonly: bool = False, timeout_s: float = 30.0):
        self.path = Path(path)
        if readonly:
            if not self.path.exists():
                raise StoreError(f"{self.path}: no such database")
            self.con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=timeout_s, isolation_level=None)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.con = sqlite3.connect(self.path, timeout=timeout_s, isolation_level=None)
        self.con.row_factory = sqlite3.Row
        try:
            self.con.execute("PRAGMA foreign_keys = ON")
            if not readonly:
                self.con.execute("PRAGMA journal_mode = WAL")
                self.con.execute("PRAGMA synchronous = NORMAL")
            version = self.con.execute("PRAGMA user_version").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            self.con.close()
            raise StoreError(f"{self.path}: not a graspdb database ({exc})") from None
        if version > SCHEMA_VERSION:
            self.con.close()
            raise StoreError(
                f"{self.path}: schema version {version} is newer than this graspdb ({SCHEMA_VERSION}); upgrade graspdb"
            )
        if version < SCHEMA_VERSION:
            if readonly:
                self.con.close()
                raise StoreError(
                    f"{self.path}: schema version {version}, expected {SCHEMA_VERSION}; run a precompute to migrate it"
                )
            self._migrate(version)

    # ------------------------------------------------------------------ plumbing

    def _migrate(self, version: int) -> None:
        for k in range(version, SCHEMA_VERSION):
            with self.transaction():
                # statement by statement: executescript() would COMMIT our transaction first
                for stmt in _statements(MIGRATIONS[k]):
                    self.con.execute(stmt)
                self.con.execute(f"PRAGMA user_version = {k + 1}")

    @contextlib.contextmanager
    def transaction(self):
        """BEGIN IMMEDIATE … COMMIT, or ROLLBACK on any exception (then re-raised)."""
        self.con.execute("BEGIN IMMEDIATE")
        try:
            yield self.con
        except BaseException:
            self.con.execute("ROLLBACK")
            raise
        else:
            self.con.execute("COMMIT")

    @contextlib.contextmanager
    def snapshot(self):
        """One read transaction (deferred BEGIN … COMMIT): every read inside sees the same state
        of the database, however a writer in another connection commits meanwhile (WAL)."""
        self.con.execute("BEGIN")
        try:
            yield self
        finally:
            if self.con.in_transaction:
                self.con.execute("COMMIT")

    def close(self) -> None:
        self.con.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` plus the foreign-key check: "ok" or the problems."""
        rows = [r[0] for r in self.con.execute("PRAGMA integrity_check")]
        fk = self.con.execute("PRAGMA foreign_key_check").fetchall()
        problems = [r for r in rows if r != "ok"] + [f"foreign key: {tuple(r)}" for r in fk]
        return "ok" if not problems else "; ".join(problems)

    # ------------------------------------------------------------------ writes

    def upsert_part(self, part_id: str, source: str, mass_kg: float, friction: float, part_in_world=None,
                    mass_properties: str | None = None) -> None:  # fmt: skip
        """Create or update a part type's catalog data (its grasps are left alone).

        mass_properties : "solid" | "estimated" (see migration 3) or None (unknown)."""
        _check_part(part_id, source, mass_kg, friction, part_in_world)
        if mass_properties not in (None, "solid", "estimated"):
            raise StoreError(f"{part_id}: mass_properties: expected solid | estimated, got {mass_properties!r}")
        piw = None if part_in_world is None else json.dumps(_matrix(part_in_world, (4, 4), f"{part_id}: part_in_world"))
        with self.transaction():
            self.con.execute(
                """INSERT INTO parts (id, source, mass_kg, friction, part_in_world, mass_properties, updated_at)
                   VALUES (?, ?, ?, ?, ?, ?, ?)
                   ON CONFLICT(id) DO UPDATE SET source = excluded.source, mass_kg = excluded.mass_kg,
                   friction = excluded.friction, part_in_world = excluded.part_in_world,
                   mass_properties = excluded.mass_properties, updated_at = excluded.updated_at""",
                (part_id, source, float(mass_kg), float(friction), piw, mass_properties, _now()),
            )

    def set_status(self, part_id: str, status: str, message: str = "") -> None:
        if status not in ("pending", "ok", "failed"):
            raise StoreError(f"{part_id}: status: expected pending | ok | failed, got {status!r}")
        with self.transaction():
            cur = self.con.execute(
                "UPDATE parts SET status = ?, message = ?, updated_at = ? WHERE id = ?",
                (status, message, _now(), part_id),
            )
            if cur.rowcount == 0:
                raise StoreError(f"{part_id}: unknown part")

    def has_version(self, part_id: str, inputs_hash: str) -> bool:
        """True when the part's *current* grasp set was computed from exactly these inputs."""
        row = self.con.execute(
            "SELECT 1 FROM parts p JOIN part_versions v ON v.id = p.current_version WHERE p.id = ? AND v.inputs_hash = ?",
            (part_id, inputs_hash),
        ).fetchone()
        return row is not None

    def replace_part(self, part_id: str, inputs_hash: str, hand_model: str, params: dict, poses: Sequence[dict],
                     grasps: Iterable[dict], geometry: dict | None = None, candidates: dict | None = None,
                     rank_by: str = "robust") -> int:  # fmt: skip
        """Store a part's new grasp set atomically; returns the new version id.

        poses      : [{"rotation": 3x3, "probability": p}] in pose order (index = stable_pose)
        grasps     : grasp records (docs/contracts.md) with "stable_pose", "quality": {"xi_N", "margin_N", …}
                     and everything else, optionally "robust": {"p_hold", "p_hold_se", "xi_q05_N",
                     "samples"}; ranks are assigned here per pose (see rank_by). An optional
                     "history" ([[stage, V_N], …]) is stored beside the record, not in it.
        rank_by    : "robust" (p_hold descending, then xi_q05_N descending, then ξ; records
                     without "robust" after those with it) or "nominal" (ξ descending)
        geometry   : optional {"kind": "mesh" | "cloud", "vertices" (V,3), "faces" (F,3) int,
                     "points" (P,3), "normals" (P,3)} in Σ_m [m] (inspection, localization)
        candidates : optional {pose: {"contacts_part_m" (C,4,3), "margin_N" (C,)}}, the
                     evaluated contact candidates (inspection)
        In one transaction: the version (a previous one with the same hash is replaced), its
        poses, grasps, geometry and candidates, the part's current pointer, status "ok"; the
        part's older versions are deleted. On any error nothing changes.
        """
        grasps = list(grasps)
        if rank_by not in RANKINGS:
            raise StoreError(f"{part_id}: rank_by: expected one of {', '.join(RANKINGS)}, got {rank_by!r}")
        geo_blob = None if geometry is None else _geometry_blob(part_id, geometry)
        cand_blobs = (
            {} if candidates is None else {int(k): _candidates_blob(part_id, int(k), v) for k, v in candidates.items()}
        )
        for k in cand_blobs:
            if not (0 <= k < len(poses)):
                raise StoreError(f"{part_id}: candidates: stable_pose {k} not among the {len(poses)} poses")
        by_pose: dict[int, list[dict]] = {}
        rob: dict[int, tuple | None] = {}
        for k, g in enumerate(grasps):
            try:
                pose = int(g["stable_pose"])
                xi, margin = float(g["quality"]["xi_N"]), float(g["quality"]["margin_N"])
            except (KeyError, TypeError, ValueError) as exc:
                raise StoreError(f"{part_id}: grasp {k}: missing or bad field {exc}") from None
            if not (0 <= pose < len(poses)):
                raise StoreError(f"{part_id}: grasp {k}: stable_pose {pose} not among the {len(poses)} poses")
            if not (xi == xi and margin == margin):
                raise StoreError(f"{part_id}: grasp {k}: quality is NaN")
            rob[id(g)] = _robust_of(part_id, k, g)
            by_pose.setdefault(pose, []).append(g)
        with self.transaction():
            if self.con.execute("SELECT 1 FROM parts WHERE id = ?", (part_id,)).fetchone() is None:
                raise StoreError(f"{part_id}: unknown part (upsert_part first)")
            self.con.execute("DELETE FROM part_versions WHERE part_id = ? AND inputs_hash = ?", (part_id, inputs_hash))
            cur = self.con.execute(
                "INSERT INTO part_versions (part_id, inputs_hash, hand_model, params, created_at) VALUES (?, ?, ?, ?, ?)",
                (part_id, inputs_hash, hand_model, json.dumps(params, sort_keys=True), _now()),
            )
            vid = cur.lastrowid
            for k, p in enumerate(poses):
                rot = _matrix(p["rotation"], (3, 3), f"{part_id}: stable pose {k}: rotation")
                sym = [_matrix(S, (3, 3), f"{part_id}: stable pose {k}: symmetries") for S in p.get("symmetries") or []]
                self.con.execute("INSERT INTO stable_poses (version_id, pose, rotation, probability, symmetries) "
                                 "VALUES (?, ?, ?, ?, ?)", (vid, k, json.dumps(rot), float(p["probability"]),
                                                            json.dumps(sym) if sym else None))  # fmt: skip
            created = _now()
            for pose, gs in by_pose.items():
                if rank_by == "robust":
                    gs.sort(key=lambda g: (rob[id(g)] is None, *(-v for v in rob[id(g)] or (0.0, 0.0)),
                                           -float(g["quality"]["xi_N"])))  # fmt: skip
                else:
                    gs.sort(key=lambda g: -float(g["quality"]["xi_N"]))
                for rank, g in enumerate(gs, start=1):
                    rec = dict(g, part_id=part_id, stable_pose=pose, rank=rank, hand_model=hand_model,
                               inputs_hash=inputs_hash, created_at=created)  # fmt: skip
                    rec.pop("grasp_id", None)
                    hist = rec.pop("history", None)
                    self.con.execute(
                        "INSERT INTO grasps (version_id, pose, rank, xi_N, margin_N, record, history, p_hold, xi_q05_N)"
                        " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            vid,
                            pose,
                            rank,
                            float(g["quality"]["xi_N"]),
                            float(g["quality"]["margin_N"]),
                            json.dumps(rec),
                            None if hist is None else json.dumps([[str(a), float(b)] for a, b in hist]),
                            *(rob[id(g)] or (None, None)),
                        ),  # fmt: skip
                    )
            if geo_blob is not None:
                self.con.execute(
                    "INSERT INTO part_geometry (version_id, kind, data) VALUES (?, ?, ?)",
                    (vid, geometry["kind"], geo_blob),
                )
            for pose, blob in cand_blobs.items():
                self.con.execute("INSERT INTO candidates (version_id, pose, data) VALUES (?, ?, ?)", (vid, pose, blob))
            self.con.execute(
                "UPDATE parts SET current_version = ?, status = 'ok', message = '', updated_at = ? WHERE id = ?",
                (vid, created, part_id),
            )
            self.con.execute("DELETE FROM part_versions WHERE part_id = ? AND id != ?", (part_id, vid))
        return vid

    def start_run(self, catalog: str, parts_total: int) -> int:
        with self.transaction():
            return self.con.execute(
                "INSERT INTO runs (catalog, parts_total, started_at) VALUES (?, ?, ?)", (catalog, parts_total, _now())
            ).lastrowid

    def update_run(self, run_id: int, parts_done: int, parts_failed: int, status: str | None = None,
                   parts_total: int | None = None) -> None:  # fmt: skip
        if status is not None and status not in RUN_STATUSES:
            raise StoreError(f"run {run_id}: status: expected {' | '.join(RUN_STATUSES)}, got {status!r}")
        with self.transaction():
            if parts_total is not None:
                self.con.execute("UPDATE runs SET parts_total = ? WHERE id = ?", (int(parts_total), run_id))
            self.con.execute(
                "UPDATE runs SET parts_done = ?, parts_failed = ?, status = COALESCE(?, status), "
                "finished_at = CASE WHEN ? IN ('done', 'failed', 'cancelled') THEN ? ELSE finished_at END WHERE id = ?",
                (parts_done, parts_failed, status, status, _now(), run_id),
            )

    # ------------------------------------------------------------------ reads

    def parts(self) -> list[dict]:
        """One record per part type (the form of ``graspdb parts``, docs/contracts.md), ordered by id."""
        rows = self.con.execute(
            """SELECT p.*, (SELECT COUNT(*) FROM stable_poses s WHERE s.version_id = p.current_version) AS n_poses,
                      (SELECT SUM(s.probability) FROM stable_poses s WHERE s.version_id = p.current_version) AS covered,
                      (SELECT COUNT(*) FROM grasps g WHERE g.version_id = p.current_version) AS n_grasps
               FROM parts p ORDER BY p.id"""
        ).fetchall()
        return [self._part_record(r) for r in rows]

    def part(self, part_id: str) -> dict | None:
        r = self.con.execute(
            """SELECT p.*, (SELECT COUNT(*) FROM stable_poses s WHERE s.version_id = p.current_version) AS n_poses,
                      (SELECT SUM(s.probability) FROM stable_poses s WHERE s.version_id = p.current_version) AS covered,
                      (SELECT COUNT(*) FROM grasps g WHERE g.version_id = p.current_version) AS n_grasps
               FROM parts p WHERE p.id = ?""",
            (part_id,),
        ).fetchone()
        return None if r is None else self._part_record(r)

    @staticmethod
    def _part_record(r: sqlite3.Row) -> dict:
        out = {"id": r["id"], "source": r["source"], "mass_kg": r["mass_kg"], "friction": r["friction"],
               "stable_poses": r["n_poses"], "grasps": r["n_grasps"], "status": r["status"]}  # fmt: skip
        if r["message"]:
            out["message"] = r["message"]
        if r["part_in_world"] is not None:
            out["part_in_world"] = json.loads(r["part_in_world"])
        if r["mass_properties"] is not None:
            out["mass_properties"] = r["mass_properties"]
        if r["covered"] is not None:  # the share of the ways the part lands that the stored poses cover
            out["covered_probability"] = min(1.0, float(r["covered"]))
        return out

    def grasps(
        self, part_id: str, stable_pose: int | None = None, limit: int | None = None, offset: int = 0
    ) -> list[dict]:
        """The part's current ranked grasps (records with ``grasp_id``), by pose then rank.

        Raises StoreError for an unknown part; [] when it has no grasps (yet)."""
        if limit is not None and limit < 0 or offset < 0:
            raise StoreError(f"limit/offset: must be >= 0, got {limit}/{offset}")
        if self.con.execute("SELECT 1 FROM parts WHERE id = ?", (part_id,)).fetchone() is None:
            raise StoreError(f"{part_id}: unknown part")
        sql = "SELECT g.id, g.record FROM grasps g JOIN parts p ON g.version_id = p.current_version WHERE p.id = ?"
        args: list = [part_id]
        if stable_pose is not None:
            sql += " AND g.pose = ?"
            args.append(int(stable_pose))
        sql += " ORDER BY g.pose, g.rank LIMIT ? OFFSET ?"
        args += [-1 if limit is None else int(limit), int(offset)]
        return [dict(json.loads(rec), grasp_id=gid) for gid, rec in self.con.execute(sql, args)]

    def grasp_page(self, part_id: str, stable_pose: int | None = None, limit: int = 20, offset: int = 0,
                   raw: bool = False) -> dict | None:  # fmt: skip
        """One page of the part's current ranked grasps in two statements (the service's hot
        path; call it inside :meth:`snapshot` so the counts and the page agree).

        Returns None for an unknown part, else {"status", "grasps_all" (the part's count),
        "total" (matching stable_pose), "records" (with grasp_id, by pose then rank)}; with
        ``raw=True`` the records are their JSON texts with ``"grasp_id"`` spliced in first
        (no decode and re-encode: the service's response bytes)."""
        if limit < 0 or offset < 0:
            raise StoreError(f"limit/offset: must be >= 0, got {limit}/{offset}")
        pose = None if stable_pose is None else int(stable_pose)
        r = self.con.execute(
            """SELECT p.current_version AS v, p.status,
                      (SELECT COUNT(*) FROM grasps g WHERE g.version_id = p.current_version) AS n_all,
                      CASE WHEN ?1 IS NOT NULL THEN  -- without stable_pose, n = n_all: count once
                          (SELECT COUNT(*) FROM grasps g WHERE g.version_id = p.current_version AND g.pose = ?1) END AS n
               FROM parts p WHERE p.id = ?2""",
            (pose, part_id),
        ).fetchone()
        if r is None:
            return None
        rows = self.con.execute(
            "SELECT id, record FROM grasps WHERE version_id = ?1 AND (?2 IS NULL OR pose = ?2) ORDER BY pose, rank LIMIT ?3 OFFSET ?4",
            (r["v"], pose, int(limit), int(offset)),
        ).fetchall()
        if raw:  # a stored record is json.dumps of a non-empty dict without grasp_id (replace_part)
            recs = [f'{{"grasp_id":{int(gid)},{rec[1:]}' for gid, rec in rows]
        else:
            recs = [dict(json.loads(rec), grasp_id=gid) for gid, rec in rows]
        return {
            "status": r["status"],
            "grasps_all": r["n_all"],
            "total": r["n_all"] if pose is None else r["n"],
            "records": recs,
        }

    def grasp(self, grasp_id: int) -> dict | None:
        """One grasp of a current set by id, or None."""
        r = self.con.execute(
            "SELECT g.id, g.record FROM grasps g JOIN parts p ON g.version_id = p.current_version WHERE g.id = ?",
            (int(grasp_id),),
        ).fetchone()
        return None if r is None else dict(json.loads(r["record"]), grasp_id=r["id"])

    def stable_poses(self, part_id: str) -> list[dict]:
        rows = self.con.execute(
            "SELECT s.pose, s.rotation, s.probability, s.symmetries FROM stable_poses s "
            "JOIN parts p ON s.version_id = p.current_version WHERE p.id = ? ORDER BY s.pose",
            (part_id,),
        ).fetchall()
        return [
            {
                "stable_pose": r["pose"],
                "rotation": json.loads(r["rotation"]),
                "probability": r["probability"],
                "symmetries": json.loads(r["symmetries"]) if r["symmetries"] else [],
            }  # fmt: skip
            for r in rows
        ]

    def params(self, part_id: str) -> dict | None:
        """The run parameters (PrecomputeOptions) of the part's current version, or None."""
        r = self.con.execute(
            "SELECT v.params FROM part_versions v JOIN parts p ON v.id = p.current_version WHERE p.id = ?", (part_id,)
        ).fetchone()
        return None if r is None else json.loads(r["params"])

    def geometry(self, part_id: str) -> dict | None:
        """The current version's geometry {"kind", "vertices", "faces", "points", "normals"}
        (numpy arrays in Σ_m [m]), or None when none was stored."""
        r = self.con.execute(
            "SELECT g.kind, g.data FROM part_geometry g JOIN parts p ON g.version_id = p.current_version WHERE p.id = ?",
            (part_id,),
        ).fetchone()
        if r is None:
            return None
        with np.load(io.BytesIO(r["data"])) as z:
            return {"kind": r["kind"], **{k: z[k] for k in GEOMETRY_ARRAYS}}

    def candidates(self, part_id: str, stable_pose: int) -> dict | None:
        """The evaluated contact candidates of a pose {"contacts_part_m" (C,4,3), "margin_N" (C,)}
        in Σ_m, best first, or None."""
        r = self.con.execute(
            "SELECT c.data FROM candidates c JOIN parts p ON c.version_id = p.current_version WHERE p.id = ? AND c.pose = ?",
            (part_id, int(stable_pose)),
        ).fetchone()
        if r is None:
            return None
        with np.load(io.BytesIO(r["data"])) as z:
            return {"contacts_part_m": z["contacts_part_m"].astype(float), "margin_N": z["margin_N"].astype(float)}

    def history(self, grasp_id: int) -> list | None:
        """A current grasp's optimization history [[stage, V_N], …] (first: the start), or None."""
        r = self.con.execute(
            "SELECT g.history FROM grasps g JOIN parts p ON g.version_id = p.current_version WHERE g.id = ?",
            (int(grasp_id),),
        ).fetchone()
        return None if r is None or r["history"] is None else json.loads(r["history"])

    def run(self, run_id: int) -> dict | None:
        r = self.con.execute("SELECT * FROM runs WHERE id = ?", (int(run_id),)).fetchone()
        return None if r is None else dict(r)

    def runs(self, limit: int = 50, offset: int = 0) -> tuple[list[dict], int]:
        """(the runs, newest first, paged; how many there are)."""
        rows = self.con.execute("SELECT * FROM runs ORDER BY id DESC LIMIT ? OFFSET ?", (int(limit), int(offset)))
        return [dict(r) for r in rows], self.con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]


# ---------------------------------------------------------------------- helpers


def _statements(script: str) -> list[str]:
    """Split a migration into statements (none of ours contains a ';' inside a literal)."""
    out, buf = [], []
    for line in script.splitlines():
        line = line.split("--", 1)[0]
        buf.append(line)
        if line.rstrip().endswith(";"):
            stmt = "\n".join(buf).strip()
            if stmt.strip(";").strip():
                out.append(stmt)
            buf = []
    if "\n".join(buf).strip():
        out.append("\n".join(buf).strip())
    return out


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _finite(part_id: str, name: str, a, shape_tail: tuple, dtype=float) -> np.ndarray:
    try:
        a = np.asarray(a, dtype=dtype)
    except (TypeError, ValueError):
        raise StoreError(f"{part_id}: {name}: expected numbers") from None
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or not np.all(np.isfinite(a)):
        raise StoreError(
            f"{part_id}: {name}: expected a finite (n, {', '.join(map(str, shape_tail))}) array, got shape {a.shape}"
        )
    return a


def _geometry_blob(part_id: str, geo: dict) -> bytes:
    if geo.get("kind") not in ("mesh", "cloud"):
        raise StoreError(f"{part_id}: geometry.kind: expected mesh | cloud, got {geo.get('kind')!r}")
    V = _finite(part_id, "geometry.vertices", geo.get("vertices", np.zeros((0, 3))), (3,))
    F = _finite(part_id, "geometry.faces", geo.get("faces", np.zeros((0, 3))), (3,), dtype=np.int64)
    P = _finite(part_id, "geometry.points", geo["points"], (3,))
    N = _finite(part_id, "geometry.normals", geo["normals"], (3,))
    if len(P) != len(N):
        raise StoreError(f"{part_id}: geometry: {len(P)} points but {len(N)} normals")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise StoreError(f"{part_id}: geometry.faces: index out of range of the {len(V)} vertices")
    return _npz(
        vertices=V.astype(np.float32),
        faces=F.astype(np.int32),
        points=P.astype(np.float32),
        normals=N.astype(np.float32),
    )


def _candidates_blob(part_id: str, pose: int, c: dict) -> bytes:
    X = np.asarray(c["contacts_part_m"], dtype=float)
    m = np.asarray(c["margin_N"], dtype=float)
    if X.ndim != 3 or X.shape[1:] != (4, 3) or m.shape != X.shape[:1] or not np.all(np.isfinite(X)):
        raise StoreError(f"{part_id}: candidates[{pose}]: expected contacts_part_m (C,4,3) finite and margin_N (C,)")
    order = np.argsort(-np.where(np.isfinite(m), m, -np.inf), kind="stable")
    return _npz(contacts_part_m=X[order].astype(np.float32), margin_N=m[order].astype(np.float32))


def _check_part(part_id, source, mass_kg, friction, part_in_world) -> None:
    import re

    if not isinstance(part_id, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", part_id):
        raise StoreError(f"id: part ids are [a-z0-9-]+, got {part_id!r}")
    if source not in ("mesh", "capture"):
        raise StoreError(f"{part_id}: source: expected mesh | capture, got {source!r}")
    for name, v in (("mass_kg", mass_kg), ("friction", friction)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v > 0) or v != v or v == float("inf"):
            raise StoreError(f"{part_id}: {name}: must be a number > 0, got {v!r}")
    if source == "capture" and part_in_world is None:
        raise StoreError(f"{part_id}: part_in_world: required for a capture")


def _matrix(m, shape, name) -> list:
    try:
        rows = [[float(x) for x in row] for row in m]
    except (TypeError, ValueError):
        raise StoreError(f"{name}: expected a {shape[0]}x{shape[1]} matrix of numbers") from None
    if (
        len(rows) != shape[0]
        or any(len(r) != shape[1] for r in rows)
        or any(x != x or abs(x) == float("inf") for r in rows for x in r)
    ):
        raise StoreError(f"{name}: expected a finite {shape[0]}x{shape[1]} matrix")
    return rows
