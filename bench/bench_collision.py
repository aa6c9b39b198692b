"""Benchmark: what the collision check (issue 18) costs and whether its grasps are collision-free.

Builds a catalog of the sample parts (``pipeline.samples``) plus every mesh of ``--meshes`` that
loads as a closed solid (each scaled so that its largest extent is ``--extent-mm``, 0.5 kg,
μ = 1), then, per part and in one process, interleaved: the part's grasps WITHOUT the check
(``clearance_margin_m=None``) and WITH it (the default), both through
``pipeline.precompute._part_grasps`` (the part's computation of ``precompute``, the records it
stores). Reports per part and stable pose: the
best ξ before and after, the share of feasible candidates and of optimized (stored-before)
grasps that the check removes, and the time per pose before and after; then runs the
independent check (``pipeline.clearance.independent_check``: trimesh's signed distance of the
link centrelines, the stable pose's floor, dense capsules) on every grasp stored with the check
and on every grasp found without it.

    python bench/bench_collision.py --meshes /tmp/meshes [--max-poses 2] [--candidates 600]
           [--yaws 1] [--json out.json]
    python bench/bench_collision.py --meshes . --representation   # grid vs surface samples

``--profile`` also times, summed over the parts and apart for the runs without and with the
check, the stages of a part (wrapped functions, each ended by ``block_until_ready``): the
candidates' screen (IK + clearance of each draw), the LP batches, IK + polyhedra, the
collision narrowing of the IK mask, the rasters' clearance, the envelope gradient, the
re-check before storing, the distance field, and the rest (Python glue). ``--warmup`` first runs
every part both ways untimed, so that the figures are a warm process's (no compilation, no first
calls): the steady cost of the check.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _public_parts(folder: Path, out: Path, extent_mm: float) -> tuple[list[str], list[str]]:
    """Rescaled copies (STL, mm) of the meshes that load as closed solids; (lines, skipped)."""
    import trimesh

    from pipeline.mesh import load_mesh_part

    lines, skipped = [], []
    for f in sorted(folder.iterdir()):
        pid = "pub-" + "".join(c if c.isalnum() else "-" for c in f.stem.lower()).strip("-")
        try:
            m = trimesh.load(f, force="mesh")
            s = extent_mm / float(np.max(m.extents))
            m.apply_scale(s)
            dst = out / f"{pid}.stl"
            dst.write_bytes(m.export(file_type="stl"))
            load_mesh_part(pid, dst, 1e-3, 0.5, None, 200)
        except Exception as exc:  # unreadable, open, empty: reported, not used
            skipped.append(f"{f.name}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
            continue
        lines.append(f"  - {{id: {pid}, mesh: {pid}.stl, unit: mm, mass_kg: 0.5, friction: 1.0}}")
    return lines, skipped


def representation(n_query: int = 20000, repeat: int = 3) -> list[dict]:
    """The part's clearance representation, measured: the signed distance grid (the choice)
    against the surface samples with normals (4,000, the synthesis's own; brute-force nearest
    sample in JAX, signed by its normal), each against trimesh's signed distance at points
    2-40 mm from the surface (where clearances are decided) of the sample meshes."""
    import jax
    import jax.numpy as jnp
    import trimesh

    from jaxgrasp.collision import sdf_lookup
    from pipeline import clearance as CLR
    from pipeline.samples import sample_meshes

    @jax.jit
    def by_samples(P, N, X):  # nearest sample, signed by its outward normal
        d2 = jnp.sum((X[:, None, :] - P[None]) ** 2, axis=-1)
        j = jnp.argmin(d2, axis=1)
        side = jnp.sum((X - P[j]) * N[j], axis=-1)
        return jnp.sign(side) * jnp.sqrt(d2[jnp.arange(len(X)), j])

    look = jax.jit(sdf_lookup)
    out = []
    for name, m in sample_meshes().items():
        m.apply_scale(1e-3)
        m.apply_translation(-m.center_mass)
        pts, face = trimesh.sample.sample_surface(m, 4000, seed=0)
        geo = {
            "kind": "mesh",
            "vertices": m.vertices,
            "faces": m.faces,
            "points": pts,
            "normals": -m.face_normals[face],
        }
        t0 = time.perf_counter()
        scene = CLR.part_scene(geo)
        build = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        X = rng.uniform(m.bounds[0] - 0.04, m.bounds[1] + 0.04, (4 * n_query, 3))
        ref = -trimesh.proximity.signed_distance(m, X)
        keep = (np.abs(ref) > 0.002) & (np.abs(ref) < 0.04)
        X, ref = X[keep][:n_query], ref[keep][:n_query]
        Xj = jnp.asarray(X)
        P, N = jnp.asarray(pts), jnp.asarray(m.face_normals[face])
        res = {}
        for label, fn in (("grid", lambda: look(scene, Xj)), ("samples", lambda: by_samples(P, N, Xj))):
            jax.block_until_ready(fn())
            ts = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                v = np.asarray(jax.block_until_ready(fn()))
                ts.append(time.perf_counter() - t0)
            e = v - ref
            res[label] = {"us_per_point": 1e6 * min(ts) / len(X), "max_over_mm": 1e3 * float(e.max()),
                          "max_abs_mm": 1e3 * float(np.abs(e).max()), "p99_abs_mm": 1e3 * float(np.percentile(np.abs(e), 99)),
                          "sign_errors": int((np.sign(v) != np.sign(ref)).sum())}  # fmt: skip
        out.append(
            {"part": name, "build_s": build, "cells": int(np.prod(np.asarray(scene.dims))), "points": len(X), **res}
        )
        print(out[-1], flush=True)
    return out


def _profile(spent: dict, phase: list) -> None:
    """Wrap the stages of a part so that their wall time adds to spent[phase[0]][label].

    Nested wrapped calls are counted once, in the outermost (the screen calls the IK and the
    clearance itself; the LP batch of ``evaluate`` calls the narrowing)."""
    import jax

    from jaxgrasp import reach, synthesis
    from pipeline import candidates, clearance, precompute

    depth = [0]

    def timed(mod, name, label):
        fn = getattr(mod, name)

        @functools.wraps(fn)
        def wrapper(*a, **k):
            if depth[0] or phase[0] not in spent:
                return fn(*a, **k)
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return jax.block_until_ready(fn(*a, **k))
            finally:
                depth[0] -= 1
                d = spent[phase[0]]
                d[label] = d.get(label, 0.0) + time.perf_counter() - t0

        setattr(mod, name, wrapper)

    timed(candidates, "screen", "candidate screen (IK + clearance per draw)")
    timed(candidates, "sample_candidates", "candidate sampling")
    timed(synthesis, "solve_margin", "LP batches")
    timed(synthesis, "_constraints", "IK + polyhedra")
    timed(synthesis, "_collision_free", "collision narrowing of the IK mask")
    timed(synthesis, "_fc_clear_small", "IK + polyhedra + narrowing in one program (<= 8 configurations)")
    timed(synthesis.CL, "rasters_valid", "reach rasters (+ their clearance with the check)")
    timed(reach, "_valid_raster_jit", "reach rasters (+ their clearance with the check)")
    timed(synthesis, "margin_gradient", "envelope gradient")
    timed(clearance, "record_clearance", "re-check before storing")
    timed(clearance, "part_scene", "distance field")
    timed(precompute, "_add_robust", "robust metric")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, required=True, help="folder of public meshes (not committed)")
    ap.add_argument("--max-poses", type=int, default=2)
    ap.add_argument("--candidates", type=int, default=600)
    ap.add_argument("--yaws", type=int, default=1, help="1: yaw 0; 2: yaws 0 and 90 deg")
    ap.add_argument("--extent-mm", type=float, default=120.0)
    ap.add_argument("--only", default="", help="comma-separated part ids (default: all)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--representation", action="store_true", help="only the grid-vs-samples measurement")
    ap.add_argument("--profile", action="store_true", help="time the stages of a part without and with the check")
    ap.add_argument("--warmup", action="store_true",
                    help="run every part both ways once first, untimed: the figures are then a warm process's")  # fmt: skip
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache()
    if args.representation:
        rep = representation()
        if args.json:
            args.json.write_text(json.dumps(rep, indent=1))
        return 0
    import trimesh

    import jaxgrasp as jg
    from pipeline import clearance as CLR
    from pipeline import precompute as P
    from pipeline.catalog import load_catalog
    from pipeline.samples import CATALOG, write_sample_catalog

    tmp = Path(tempfile.mkdtemp(prefix="bench-collide-"))
    write_sample_catalog(tmp)
    lines, skipped = _public_parts(args.meshes, tmp, args.extent_mm)
    (tmp / "catalog.yaml").write_text(CATALOG + "\n".join(lines) + "\n")
    cat = load_catalog(tmp / "catalog.yaml")
    only = set(filter(None, args.only.split(",")))
    specs = [s for s in cat.parts if not only or s.id in only]
    hand = jg.paper_hand()
    yaws = (0.0, 1.5707963267948966)[: args.yaws]
    on = P.PrecomputeOptions(max_poses=args.max_poses, yaws=yaws, n_candidates=args.candidates)
    off = dataclasses.replace(on, clearance_margin_m=None)
    print(
        f"{len(specs)} parts ({len(lines)} public meshes used, {len(skipped)} skipped), options {on.params()}",
        flush=True,
    )
    for s in skipped:
        print(f"  skipped {s}", flush=True)
    spent: dict = {"without": {}, "with": {}}
    phase = ["without"]
    if args.profile:
        _profile(spent, phase)
    walls: dict = {"without": 0.0, "with": 0.0}
    rows, checks, load = [], [], []
    if args.warmup:  # the process's compilations and first calls, not counted
        phase[0] = "off"
        t0 = time.perf_counter()
        for spec in specs:
            for o in (off, on):
                try:
                    P._part_grasps(hand, spec, o, [])
                except ValueError:
                    break
        print(f"warm-up (every part both ways, untimed): {time.perf_counter() - t0:.1f} s", flush=True)
    for n, spec in enumerate(specs):
        load.append(os.getloadavg()[0])
        before = []
        t0 = time.perf_counter()
        phase[0] = "without"
        try:
            part, poses, rec_off, _, _ = P._part_grasps(hand, spec, off, before)
        except ValueError as exc:
            print(f"[{spec.id}] skipped: {exc}", flush=True)
            continue
        t_off = time.perf_counter() - t0
        after: list = []
        phase[0] = "with"
        t0 = time.perf_counter()
        _, _, rec_on, _, _ = P._part_grasps(hand, spec, on, after)  # what precompute stores
        t_on = time.perf_counter() - t0
        phase[0] = "off"  # the benchmark's own checks below are not timed
        walls["without"] += t_off
        walls["with"] += t_on
        # the optimized grasps found without the check that it would have removed
        scene0 = CLR.part_scene(part.geometry)
        removed = {}
        for k in range(len(poses)):
            rk = [r for r in rec_off if r["stable_pose"] == k]
            if rk:
                cl = CLR.record_clearance(hand, rk, CLR.with_floor(scene0, part.floors[k]))
                removed[k] = (int((cl < on.clearance_margin_m).sum()), len(rk))
        mesh = (
            trimesh.Trimesh(part.geometry["vertices"], part.geometry["faces"], process=False)
            if part.geometry["kind"] == "mesh"
            else None
        )
        floors = dict(enumerate(part.floors))
        chk_on = CLR.independent_check(hand, rec_on, mesh, floors, on.clearance_margin_m) if mesh is not None else []
        chk_off = CLR.independent_check(hand, rec_off, mesh, floors, on.clearance_margin_m) if mesh is not None else []
        checks.append({"part": spec.id, "stored": len(rec_on), "failing_with_check": sum(not c["ok"] for c in chk_on),
                       "found_without": len(rec_off), "failing_without": sum(not c["ok"] for c in chk_off),
                       "inside_mm_max_with": max([c["inside_m"] * 1e3 for c in chk_on], default=None),
                       "below_floor_mm_max_with": max([c["below_floor_m"] * 1e3 for c in chk_on], default=None),
                       "capsule_mm_min_with": min([c["capsule_m"] * 1e3 for c in chk_on], default=None),
                       "inside_mm_max_without": max([c["inside_m"] * 1e3 for c in chk_off], default=None)})  # fmt: skip
        pb = {d["pose"]: d for d in before if "pose" in d}
        pa = {d["pose"]: d for d in after if "pose" in d}
        sdf_s = next((d["sdf_s"] for d in after if "sdf_s" in d), 0.0)
        for k in sorted(pb):
            b, a = pb[k], pa.get(k, {})
            fb, fa = b.get("feasible", 0), a.get("feasible", 0)
            rows.append({"part": spec.id, "pose": k, "xi_before": b["best_xi_N"], "xi_after": a.get("best_xi_N"),
                         "cand_removed": (1 - fa / fb) if fb else None, "cand_feasible": [fb, fa],
                         "opt_removed": removed.get(k), "s_before": b["seconds"], "s_after": a.get("seconds"),
                         "sdf_s": sdf_s / max(1, len(pb))})  # fmt: skip
        c = checks[-1]
        for r in rows[-len(pb) :] if pb else []:
            print(f"  pose {r['pose']}: xi {r['xi_before']} -> {r['xi_after']}, feasible candidates {r['cand_feasible']}, "
                  f"optimized removed {r['opt_removed']}, s {r['s_before']:.1f} -> {r['s_after']}", flush=True)  # fmt: skip
        if args.json:  # after every part, so that a long run can be read before it ends
            args.json.write_text(json.dumps({"rows": rows, "checks": checks, "skipped": skipped, "load": load,
                                             "options": on.params(), "partial": True,
                                             "profile": spent if args.profile else None}, indent=1, default=float))  # fmt: skip
        print(f"[{n + 1}/{len(specs)}] {spec.id}: {len(poses)} poses, without {t_off:.1f} s / with {t_on:.1f} s, "
              f"stored {c['stored']} (failing the independent check: {c['failing_with_check']}), "
              f"without the check {c['found_without']} found, {c['failing_without']} failing; load {load[-1]:.1f}", flush=True)  # fmt: skip
    print(
        "\n| part | pose | best ξ before [N] | after [N] | candidates removed | optimized removed | s/pose before | after |"
    )
    print("|---|---|---|---|---|---|---|---|")
    f = lambda v, fmt: "–" if v is None else format(v, fmt)
    for r in rows:
        om = "–" if r["opt_removed"] is None else f"{r['opt_removed'][0]}/{r['opt_removed'][1]}"
        print(f"| {r['part']} | {r['pose']} | {f(r['xi_before'], '.2f')} | {f(r['xi_after'], '.2f')} | "
              f"{f(None if r['cand_removed'] is None else 100 * r['cand_removed'], '.0f')} % | {om} | "
              f"{r['s_before']:.1f} | {f(r['s_after'], '.1f')} |")  # fmt: skip
    sb = sum(r["s_before"] for r in rows)
    sa = sum(r["s_after"] or 0.0 for r in rows) + sum(r["sdf_s"] for r in rows)
    stored = sum(c["stored"] for c in checks)
    fail = sum(c["failing_with_check"] for c in checks)
    fb = sum(c["failing_without"] for c in checks)
    nb = sum(c["found_without"] for c in checks)
    print(f"\ntime per pose: {sb / max(1, len(rows)):.2f} s without, {sa / max(1, len(rows)):.2f} s with the check "
          f"(incl. the distance field), {100 * (sa / sb - 1) if sb else 0:+.0f} %; load average {np.mean(load):.1f} on {os.cpu_count()} cores")  # fmt: skip
    print(f"independent check: {fail} of {stored} grasps stored with the check fail; without it {fb} of {nb} fail")
    if args.profile:
        print("\n| stage (summed over the parts) | without [s] | with [s] |\n|---|---|---|")
        labels = sorted(set(spent["without"]) | set(spent["with"]), key=lambda k: -spent["with"].get(k, 0.0))
        for k in labels:
            print(f"| {k} | {spent['without'].get(k, 0.0):.1f} | {spent['with'].get(k, 0.0):.1f} |")
        for ph in ("without", "with"):
            spent[ph]["rest (glue)"] = walls[ph] - sum(spent[ph].values())
        print(f"| rest (glue) | {spent['without']['rest (glue)']:.1f} | {spent['with']['rest (glue)']:.1f} |")
        print(f"| whole parts | {walls['without']:.1f} | {walls['with']:.1f} |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "checks": checks, "skipped": skipped, "load": load,
                                         "options": on.params(), "profile": spent if args.profile else None},
                                        indent=1, default=float))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
