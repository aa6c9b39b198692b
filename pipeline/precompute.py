"""The batch: catalog → parts → stable poses → contact candidates → synthesis → ranked grasps in SQLite.

For each part of the catalog:

1. the inputs hash (the mesh's bytes or every file of the capture folder, the catalog entry,
   the hand model, the parameters, the code version); a part whose current grasp set has the
   same hash is skipped;
2. the part (:func:`load_part`): a mesh (:mod:`pipeline.mesh`: Σ_m, mass, surface points,
   stable poses) or a stereo capture (:mod:`pipeline.capture`: the cleaned cloud, Σ_m at the
   estimated centre of mass, the observed resting pose, ``part_in_world``);
3. per stable pose, per yaw of the part about the vertical: sampled contact candidates
   evaluated in one engine batch (:mod:`pipeline.candidates`), the best as the start;
4. :func:`jaxgrasp.synthesize` over the pose's yaws (ranked grasps); candidates, starts,
   rasters and contact moves whose hand would come closer than ``clearance_margin_m`` to the
   part or to the pose's floor are invalid (:mod:`jaxgrasp.collision`, the part's distance
   field from :mod:`pipeline.clearance`), and every grasp is re-checked before it is stored,
   with its smallest clearance as ``clearance_m``; a pose that keeps no grasp at ``yaws`` is
   tried again at ``fallback_yaws`` (3-4 once more);
5. :meth:`db.store.Store.replace_part`: the part's new grasp set in one transaction.

Steps 2-4 are :func:`compute_part`, which an executor (:mod:`pipeline.executors`: this
process, or Ray tasks on a cluster) runs; steps 1 and 5 stay in this process, the store's
only writer.

A part that fails is reported (one line naming the part and the file or field), marked
failed in the store, and the batch goes on. Interrupting the batch loses at most the part
in progress: finished parts are committed, and a rerun skips them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from jaxgrasp.polyhedron import DEFAULT_MODE

CODE_VERSION = "0.2.1"  #: part of the inputs hash: a new version recomputes every part (0.2.1: robust selection)
KEEP_CANDIDATES = 1000  #: evaluated candidates stored per pose for inspection (best first)


@dataclasses.dataclass(frozen=True)
class PrecomputeOptions:
    """The batch's parameters; all of them go into the inputs hash and the stored ``params``."""

    n_points: int = 4000  #: surface samples per part
    max_poses: int = 4  #: stable poses kept per part (most likely first): the cap
    min_pose_probability: float = 0.01  #: stable poses (symmetric ones merged) at least this likely are kept
    yaws: tuple = (0.0, 1.5707963267948966)  #: rotations of the resting part about the vertical [rad]
    #: yaws tried, those not in ``yaws``, for a stable pose that keeps no grasp at ``yaws``: the
    #: part turned about the vertical shows the hand other faces (multiples of 45°) [rad]
    fallback_yaws: tuple = tuple(k * 0.7853981633974483 for k in range(8))
    n_candidates: int = 3000  #: contact candidates per pose and yaw
    K: int = 8  #: friction-cone edges of the polyhedra (27)-(28)
    mode: str = DEFAULT_MODE  #: polyhedron (jaxgrasp.polyhedron.MODES); stored with the run's parameters
    extended: bool = False  #: also search p_m,y and ψ in the synthesis
    clearance_margin_m: float | None = 0.003  #: smallest hand-part and hand-floor clearance [m]; None: no check
    rank: str = "robust"  #: order of a pose's grasps: "robust" (P(hold), then ξ_q05) or "nominal" (ξ)

    def __post_init__(self):
        if self.rank not in ("robust", "nominal"):
            raise ValueError(f"rank: expected robust or nominal, got {self.rank!r}")
        if not 0.0 <= self.min_pose_probability <= 1.0:
            raise ValueError(f"min_pose_probability: expected a value in [0, 1], got {self.min_pose_probability!r}")

    def params(self) -> dict:
        return dataclasses.asdict(self)


def inputs_hash(spec, hand_name: str, opt: PrecomputeOptions) -> str:
    """What a part's grasps depend on, hashed (32 hex digits): the mesh's bytes or every file of
    the capture folder, the catalog entry (``com_m`` only where given), the hand's name, the
    options and CODE_VERSION."""
    h = hashlib.sha256()
    if spec.source == "mesh":
        h.update(Path(spec.path).read_bytes())
    else:  # every file of the capture folder, by relative name
        for f in sorted(p for p in Path(spec.path).rglob("*") if p.is_file()):
            h.update(str(f.relative_to(spec.path)).encode() + b"\0" + f.read_bytes())
    meta = {"id": spec.id, "source": spec.source, "unit": spec.unit, "mass_kg": spec.mass_kg, "density": spec.density_kg_m3,
            "friction": spec.friction, "hand": hand_name, "params": opt.params(), "code": CODE_VERSION}  # fmt: skip
    if spec.com_m is not None:  # only when given, so the other parts' hashes stay as they were
        meta["com_m"] = list(spec.com_m)
    if getattr(spec, "uncertainty", None) is not None:
        from jaxgrasp.robust import as_mapping

        meta["uncertainty"] = as_mapping(spec.uncertainty)
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()[:32]


@dataclasses.dataclass(frozen=True)
class LoadedPart:
    """A part ready for the synthesis, from either source (Σ_m, SI)."""

    points: np.ndarray  #: (P, 3) surface points in Σ_m [m]
    normals: np.ndarray  #: (P, 3) inward unit normals
    mass_kg: float
    poses: list  #: [(R_wm (3, 3), probability)]: resting poses, world +Z up
    geometry: dict  #: for the store (kind mesh | cloud)
    part_in_world: np.ndarray | None  #: (4, 4) captures only
    mass_properties: str = "solid"  #: "solid" (a closed mesh) | "estimated" (open mesh, capture: from the hull)
    floors: list | None = None  #: per pose, the floor in Σ_m: (up normal (3,), h), height = n·x - h
    symmetries: list | None = (
        None  #: per pose, the rotations S of Σ_m merging its symmetric twins (mesh.stable_pose_classes)
    )


def load_part(spec, opt: PrecomputeOptions) -> LoadedPart:
    """A catalog entry's geometry: a mesh (stable poses from trimesh) or a stereo capture (the
    observed resting pose, Σ_m at the estimated centre of mass with the world's axes)."""
    if spec.source == "mesh":
        from pipeline.mesh import load_mesh_part, stable_pose_classes

        part = load_mesh_part(spec.id, spec.path, spec.scale, spec.mass_kg, spec.density_kg_m3, opt.n_points,
                              com_m=spec.com_m)  # fmt: skip
        geo = {
            "kind": "mesh",
            "vertices": part.mesh.vertices,
            "faces": part.mesh.faces,
            "points": part.points,
            "normals": part.normals,
        }
        from pipeline.clearance import mesh_floor

        classes = stable_pose_classes(part, opt.min_pose_probability, opt.max_poses)
        poses = [(c["rotation"], c["probability"]) for c in classes]
        floors = [mesh_floor(R, part.mesh.vertices) for R, _ in poses]
        return LoadedPart(part.points, part.normals, part.mass_kg, poses, geo, None,
                          "estimated" if part.open_surface else "solid", floors,
                          [c["symmetries"] for c in classes])  # fmt: skip
    from pipeline.capture import load_capture

    cap = load_capture(spec.path, spec.unit, spec.id)
    P, N = cap.points_part, -cap.normals_world  # inward, as the fingers push
    if len(P) > opt.n_points:  # the synthesis works on a bounded, deterministic subset
        keep = np.sort(np.random.default_rng(0).choice(len(P), opt.n_points, replace=False))
        P, N = P[keep], N[keep]
    geo = {"kind": "cloud", "vertices": cap.points_part, "faces": np.zeros((0, 3), int), "points": P, "normals": N}
    from pipeline.clearance import plane_floor

    floors = [plane_floor(cap.floor, cap.com_world)]  # the bucket floor found by RANSAC
    return LoadedPart(P, N, float(spec.mass_kg), [(cap.R_rest, 1.0)], geo, cap.part_in_world, "estimated", floors)


def _stored_params(spec, opt: PrecomputeOptions) -> dict:
    """The run parameters stored with a part's version, with the part's uncertainty model (the
    recording redraws the robust samples with it)."""
    from jaxgrasp import robust as RB

    u = spec.uncertainty if getattr(spec, "uncertainty", None) is not None else RB.uncertainty(**RB.DEFAULTS)
    return dict(opt.params(), uncertainty=RB.as_mapping(u))


def _add_robust(hand, spec, obj, optimized: list, records: list, opt: PrecomputeOptions) -> None:
    """The robust metric (jaxgrasp.robust) of every optimized grasp of the part, all poses in
    one batch, into each record's "robust" field. optimized: [(Grasp, R_hw (3, 3))]."""
    from jaxgrasp import robust as RB

    if not optimized:
        return
    u = spec.uncertainty if getattr(spec, "uncertainty", None) is not None else RB.uncertainty(**RB.DEFAULTS)
    res = RB.robust_evaluate(hand, [g for g, _ in optimized], obj.points, obj.normals, obj.mass_kg, obj.mu, u,
                             R_hw=np.stack([R for _, R in optimized]), K=opt.K, mode=opt.mode)  # fmt: skip
    for k, rec in enumerate(records):
        rec["robust"] = res.record(k)


def _robust_selection(records: list, grasps: list, n_keep: int) -> tuple[list, dict]:
    """Per stable pose and orientation, the n_keep records best in the robust order (P(hold),
    then ξ_q05, then ξ) among the synthesis's distinct optima that passed the clearance check.

    The nominal selection keeps the n_keep largest V* (the synthesis's own order): an optimum
    at the edge of its object area has the largest V* and often the smallest P(hold), so the
    robust metric, already computed for every optimum, chooses instead. records: the records
    with "robust" (jaxgrasp.robust's record), grasps: their synthesis Grasps (same order).
    Returns (the kept records in their input order, {"evaluated", "kept", "groups",
    "groups_changed": groups whose kept set differs from the nominal selection's, "top1": per
    group [pose, orientation, the robust top-1's P(hold) in the nominal set, in the kept set]}).
    """
    groups: dict = {}
    for j, (rec, g) in enumerate(zip(records, grasps, strict=True)):
        groups.setdefault((rec["stable_pose"], g.orientation), []).append(j)
    keep, changed, top1 = [], 0, []
    for (pose, o), js in groups.items():
        rob = [records[j]["robust"] for j in js]
        xi = [records[j]["quality"]["xi_N"] for j in js]
        order = np.lexsort(
            (-np.asarray(xi), -np.array([r["xi_q05_N"] for r in rob]), -np.array([r["p_hold"] for r in rob]))
        )
        kept = {js[i] for i in order[:n_keep]}
        nominal = {js[i] for i in np.argsort([-grasps[j].margin for j in js], kind="stable")[:n_keep]}
        changed += kept != nominal
        keep += kept
        best = lambda js: max(records[j]["robust"]["p_hold"] for j in js)
        top1.append([int(pose), int(o), best(nominal), best(kept)])
    keep.sort()
    sel = {"evaluated": len(records), "kept": len(keep), "groups": len(groups), "groups_changed": changed, "top1": top1}
    return [records[j] for j in keep], sel


def _pose_attempt(hand, obj, opt: PrecomputeOptions, sopt, coll, R_wm, k: int, cstats: dict, yaws):
    """One stable pose at the given yaws: candidates at each yaw, the synthesis over the yaws
    that have a start, the clearance re-check before storing. Returns (records, [(Grasp,
    R_hw)], the candidate evaluations per yaw, grasps found before the re-check, grasps evaluated)."""
    from jaxgrasp import synthesis as S
    from pipeline import candidates as C
    from pipeline import clearance as CLR

    Rs, idx, p0, evs, n_eval = [], [], [], [], 0
    for yaw in yaws:
        R_hm = S.rot_y(yaw) @ C.R_HW @ R_wm
        starts, ne, ev = C.best_candidates(hand, obj, R_hm, opt.n_candidates, keep=1, K=opt.K, mode=opt.mode,
                                           collision=coll, stats=cstats)  # fmt: skip
        n_eval += ne
        evs.append(ev)
        if starts:
            Rs.append(R_hm)
            idx.append(starts[0][0])
            p0.append(starts[0][1])
    recs, gopt = [], []
    if Rs:
        res = S.synthesize(hand, obj, np.stack(Rs), np.stack(idx), np.stack(p0), (0.0, 0.0), sopt, collision=coll)
        n_eval += res.stats["grasps_evaluated"]
        hist = res.stats["history_by_orientation"]
        recs = [dict(g.record(), stable_pose=k, history=hist.get(g.orientation)) for g in res.grasps]
        gopt = [(g, g.R_hm @ R_wm.T) for g in res.grasps]
    found = len(recs)
    if coll is not None and recs:  # every grasp re-checked before it is stored
        cl = CLR.record_clearance(hand, recs, coll.scene)
        keep = [j for j, c in enumerate(cl) if c >= coll.margin]
        recs = [dict(recs[j], clearance_m=float(cl[j])) for j in keep]
        gopt = [gopt[j] for j in keep]
    return recs, gopt, evs, found, n_eval


def _part_grasps(hand, spec, opt: PrecomputeOptions, stats: list | None = None):
    """(the loaded part, poses for the store, grasp records, candidates evaluated, candidates).

    stats : if given, one dict per stable pose is appended (seconds, candidate counts, grasps
    found and removed by the final check, best ξ) and one {"sdf_s"} for the part's field."""
    from jaxgrasp import synthesis as S
    from jaxgrasp.collision import Collision
    from pipeline import clearance as CLR

    part = load_part(spec, opt)
    margin = opt.clearance_margin_m
    t_sdf = time.perf_counter()
    scene0 = None if margin is None else CLR.part_scene(part.geometry, pad=CLR.grid_pad(hand, margin))
    if stats is not None:
        stats.append({"sdf_s": time.perf_counter() - t_sdf})
    obj = S.ObjectModel(part.points, part.normals, part.mass_kg, spec.friction, name=spec.id)
    poses = part.poses
    records, n_eval, optimized = [], 0, []
    n_keep = S.SynthesisOptions().n_results
    sopt = S.SynthesisOptions(
        K=opt.K,
        mode=opt.mode,
        **({} if opt.extended else {"grid_y": (0.0,), "grid_psi": (0.0,)}),
        # ranked robustly, the synthesis returns every distinct optimum and the robust metric
        # chooses which n_keep of them are stored (_robust_selection)
        **({"n_results": S.SynthesisOptions().n_starts} if opt.rank == "robust" else {}),
    )
    cands = {}
    for k, (R_wm, _prob) in enumerate(poses):
        t_pose = time.perf_counter()
        coll = None if scene0 is None else Collision(CLR.with_floor(scene0, part.floors[k]), float(margin))
        cstats: dict = {}
        args = (hand, obj, opt, sopt, coll, R_wm, k, cstats)
        pose_recs, pose_opt, evs, n_found, ne = _pose_attempt(*args, opt.yaws)
        n_eval += ne
        fallback = [y for y in opt.fallback_yaws if not any(abs(y - x) < 1e-9 for x in opt.yaws)]
        if not pose_recs and fallback:  # an empty pose: the part turned by the other yaws
            pose_recs, pose_opt, evs2, n_found, ne = _pose_attempt(*args, fallback)
            n_eval += ne
            evs += evs2
            cstats["fallback_yaws"] = len(fallback)
        X = np.concatenate([e["contacts_part_m"] for e in evs])
        m = np.concatenate([e["margin_N"] for e in evs])
        keep = np.argsort(-np.where(np.isfinite(m), m, -np.inf), kind="stable")[:KEEP_CANDIDATES]
        cands[k] = {"contacts_part_m": X[keep], "margin_N": m[keep]}
        records += pose_recs
        optimized += pose_opt
        if stats is not None:
            xi = [r["quality"]["xi_N"] for r in pose_recs]
            stats.append({"pose": k, "seconds": time.perf_counter() - t_pose, **cstats, "grasps": len(pose_recs),
                          "removed_at_store": n_found - len(pose_recs), "best_xi_N": max(xi) if xi else None})  # fmt: skip
    _add_robust(hand, spec, obj, optimized, records, opt)
    if opt.rank == "robust":
        records, sel = _robust_selection(records, [g for g, _ in optimized], n_keep)
        if stats is not None:
            stats.append({"robust_selection": sel})
    sym = part.symmetries or [[] for _ in poses]
    store_poses = [{"rotation": R.tolist(), "probability": p, "symmetries": [np.asarray(S).tolist() for S in sym[k]]}
                   for k, (R, p) in enumerate(poses)]  # fmt: skip
    return part, store_poses, records, n_eval, cands


@dataclasses.dataclass(frozen=True)
class PartResult:
    """What a part's computation hands the driver to store (all picklable: a Ray worker sends it)."""

    mass_kg: float
    mass_properties: str  #: "solid" (a closed mesh) | "estimated" (an open mesh or a capture)
    part_in_world: np.ndarray | None
    geometry: dict
    poses: list  #: [{"rotation", "probability"}] for the store
    records: list  #: grasp records
    n_eval: int  #: grasps evaluated
    candidates: dict
    seconds: float  #: wall time of the computation [s]


def compute_part(hand, spec, opt: PrecomputeOptions) -> PartResult:
    """One part's whole computation (load, stable poses, candidates, synthesis), no store access:
    the unit of work of every executor (:mod:`pipeline.executors`)."""
    t0 = time.perf_counter()
    part, poses, records, n_eval, cands = _part_grasps(hand, spec, opt)
    return PartResult(part.mass_kg, part.mass_properties, part.part_in_world, part.geometry, poses, records, n_eval,
                      cands, time.perf_counter() - t0)  # fmt: skip


def precompute(catalog_path, db_path, opt: PrecomputeOptions | None = None, out=sys.stdout, run_id: int | None = None,
               executor: str = "local", address: str | None = None) -> dict:  # fmt: skip
    """Run the batch over the catalog at ``catalog_path`` into the store at ``db_path``.

    Progress goes to ``out`` (one line per part as it finishes, a bar, an ETA). Returns the summary
    {"parts": [one row per part: {"part", "status"} and, by status, "ok": "poses", "grasps",
    "best_xi_N", "evaluated", "seconds"; "skipped (unchanged)": "grasps"; "failed": "message"],
    "failed": number of failed parts, including catalog entries that did not validate,
    "seconds": wall time}.

    run_id: report progress in this existing ``runs`` row (the service creates it) instead of a new one.
    executor: "local" (this process) or "ray" (a Ray cluster at ``address``; None: a local one);
    either way this process is the store's only writer (:mod:`pipeline.executors`)."""
    import jaxgrasp as jg
    from db.store import Store
    from pipeline.catalog import load_catalog
    from pipeline.executors import ExecutorError, check_executor, run_parts

    check_executor(executor, address)
    opt = opt or PrecomputeOptions()
    t_all = time.perf_counter()
    cat = load_catalog(catalog_path)
    hand = jg.paper_hand() if cat.hand == "paper" else jg.load_hand(cat.hand)
    hand_name = hand.name
    rows = []
    for label, msg in cat.errors:
        print(f"FAILED {label}: {msg}", file=out, flush=True)
        rows.append({"part": label, "status": "failed", "message": msg})
    total = len(cat.parts)
    with Store(db_path) as st:
        if run_id is None:
            run = st.start_run(str(Path(catalog_path).resolve()), total + len(cat.errors))
        else:
            run = int(run_id)
            st.update_run(run, 0, 0, parts_total=total + len(cat.errors))
        c = {"finished": 0, "done": 0, "failed": len(cat.errors), "n_eval": 0}

        def progress():
            st.update_run(run, c["done"], c["failed"])
            n, el = c["finished"], time.perf_counter() - t_all
            eta = el / n * (total - n)
            bar = "#" * round(20 * n / total) + "-" * (20 - round(20 * n / total))
            print(
                f"    [{bar}] {n}/{total} parts, {c['n_eval'] / el:,.0f} grasps evaluated/s, "
                + (f"ETA {int(eta // 60)}m{int(eta % 60):02d}s" if n < total else f"done in {el:.1f} s"),
                file=out,
                flush=True,
            )

        def failed(spec, exc):
            c["failed"] += 1
            c["finished"] += 1
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if not isinstance(exc, (ValueError, OSError, ExecutorError)):  # a bug, not bad input: say so
                msg = f"{spec.id}: internal error ({type(exc).__name__}: {msg}); please report it"
            print(f"[{c['finished']}/{total}] FAILED {msg}", file=out, flush=True)
            rows.append({"part": spec.id, "status": "failed", "message": msg})
            try:
                if st.part(spec.id) is not None:
                    st.set_status(spec.id, "failed", msg)
            except ValueError:
                pass
            progress()

        def jobs():  # consumed lazily: the local executor hashes a part just before computing it
            for spec in cat.parts:
                print(f"  -> {spec.id} ({spec.source}: {Path(spec.path).name})", file=out, flush=True)
                try:
                    h = inputs_hash(spec, hand_name, opt)
                    if st.has_version(spec.id, h):
                        rows.append(
                            {"part": spec.id, "status": "skipped (unchanged)", "grasps": st.part(spec.id)["grasps"]}
                        )
                        c["finished"] += 1
                        c["done"] += 1
                        print(f"[{c['finished']}/{total}] {spec.id}: unchanged, skipped", file=out, flush=True)
                        progress()
                        continue
                except Exception as exc:
                    failed(spec, exc)
                    continue
                yield spec, h

        def _drive(results):
            for (spec, h), res in results:
                try:
                    if isinstance(res, BaseException):
                        raise res
                    st.upsert_part(spec.id, spec.source, res.mass_kg, spec.friction, res.part_in_world,
                                   mass_properties=res.mass_properties)  # fmt: skip
                    if not res.records:
                        raise ValueError(
                            f"{spec.id}: no grasp found in {len(res.poses)} stable poses ({res.n_eval} candidates evaluated)"
                        )
                    st.replace_part(spec.id, h, hand_name, _stored_params(spec, opt), res.poses, res.records,
                                    geometry=res.geometry, candidates=res.candidates, rank_by=opt.rank)  # fmt: skip
                except Exception as exc:
                    failed(spec, exc)
                    continue
                dt, n_eval = res.seconds, res.n_eval
                best = max(r["quality"]["xi_N"] for r in res.records)
                rows.append({"part": spec.id, "status": "ok", "poses": len(res.poses), "grasps": len(res.records),
                             "best_xi_N": best, "evaluated": n_eval, "seconds": dt})  # fmt: skip
                c["finished"] += 1
                c["done"] += 1
                c["n_eval"] += n_eval
                print(f"[{c['finished']}/{total}] {spec.id}: {len(res.poses)} poses, {len(res.records)} grasps (best xi {best:.1f} N), "
                      f"{n_eval:,} grasps evaluated in {dt:.1f} s ({n_eval / dt:,.0f}/s)", file=out, flush=True)  # fmt: skip
                progress()

        try:
            _drive(run_parts(executor, jobs(), hand, opt, address))
        except BaseException:  # the executor failed (e.g. the Ray cluster went away) or we were stopped
            st.update_run(run, c["done"], c["failed"], status="failed")
            raise
        st.update_run(run, c["done"], c["failed"], status="failed" if c["failed"] else "done")
    return {"parts": rows, "failed": c["failed"], "seconds": time.perf_counter() - t_all}


# ---------------------------------------------------------------------- the command


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``graspdb precompute`` (and of ``python -m pipeline.precompute``)."""
    p.add_argument("catalog", help="catalog YAML (docs/contracts.md, Catalog)")
    p.add_argument("--db", required=True, help="SQLite file (created if missing)")
    p.add_argument("--max-poses", type=int, default=4, help="at most this many stable poses per part (default 4)")
    p.add_argument("--min-pose-probability", type=float, default=0.01,
                   help="store every stable pose at least this likely (symmetric twins merged; default 0.01), up to --max-poses")  # fmt: skip
    p.add_argument("--candidates", type=int, default=3000, help="contact candidates per pose and yaw (default 3000)")
    p.add_argument("--rrd", default=None, help="also write a rerun recording of the run (FILE.rrd)")
    p.add_argument(
        "--rank", choices=("robust", "nominal"), default="robust",
        help="order of each pose's grasps: robust (P(hold), then xi_q05; default) or nominal (xi)",
    )  # fmt: skip
    p.add_argument(
        "--run-id", type=int, default=None, help="report progress in this existing run (the service creates it)"
    )
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where parts are computed: this process (local, default) or a Ray cluster (ray)")  # fmt: skip
    p.add_argument("--address", default=None,
                   help="--executor ray: the cluster's address (e.g. 10.0.0.5:6379; default: start a local Ray)")  # fmt: skip


def print_summary(summary: dict, db_path) -> None:
    """The table the command prints after the batch: one line per part, then the totals."""
    print()
    print(f"{'part':24s} {'status':22s} {'poses':>5s} {'grasps':>6s} {'best xi [N]':>11s} {'evaluated':>10s} {'s':>6s}")
    for r in summary["parts"]:
        xi = f"{r['best_xi_N']:.1f}" if "best_xi_N" in r else ""
        secs = f"{r['seconds']:.1f}" if "seconds" in r else ""
        print(
            f"{r['part'][:24]:24s} {r['status'][:22]:22s} {r.get('poses', ''):>5} {r.get('grasps', ''):>6} {xi:>11s} {r.get('evaluated', ''):>10} {secs:>6s}"
        )
        if r.get("message"):
            print(f"    {r['message']}")
    print(f"{len(summary['parts'])} parts, {summary['failed']} failed, {summary['seconds']:.1f} s; database {db_path}")


def run_command(args: argparse.Namespace) -> int:
    """``graspdb precompute``: the batch, its table, the optional recording; exit code 1 when a
    part failed. Bad input raises (ValueError, OSError) for the caller to report in one line."""
    opt = PrecomputeOptions(max_poses=args.max_poses, n_candidates=args.candidates, rank=args.rank,
                            min_pose_probability=args.min_pose_probability)  # fmt: skip
    summary = precompute(args.catalog, args.db, opt, run_id=args.run_id, executor=args.executor, address=args.address)
    print_summary(summary, args.db)
    if args.rrd:
        from pipeline.inspection import write_run_recording

        r = write_run_recording(args.db, args.rrd, part_ids=[p["part"] for p in summary["parts"]])
        print(
            f"recording of the run: {r['path']} ({r['bytes'] / 1e6:.2f} MB, {r['parts']} parts, {r['grasps']} grasps, {r['seconds']:.1f} s)"
        )
    return 1 if summary["failed"] else 0


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.precompute CATALOG --db PATH ...``: the same command without the
    ``graspdb`` front end, so that the REST service's runs start the batch without depending
    on the command line above it. Same arguments, output, errors and exit codes."""
    ap = argparse.ArgumentParser(
        prog="graspdb precompute", description="run the batch over a catalog into a grasp database"
    )
    add_arguments(ap)
    return run_reported(run_command, ap.parse_args(argv))


def run_reported(command, args: argparse.Namespace) -> int:
    """Run ``command(args) -> exit code`` as both front ends (``graspdb``, this module's
    :func:`main`) do: the compilation cache on; bad input (ValueError, OSError: CatalogError,
    StoreError, missing files) one line on stderr and exit code 2; Ctrl-C exit code 130; never
    a traceback for either."""
    try:
        import jaxgrasp

        jaxgrasp.enable_compilation_cache()
        return command(args)
    except (ValueError, OSError) as exc:
        print(f"graspdb: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("graspdb: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
