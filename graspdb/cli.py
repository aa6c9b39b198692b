"""The ``graspdb`` command line: one console script in front of the batch, the store, the service
and the paper's examples.

It sits above every other package (``jaxgrasp`` <- ``db`` <- ``pipeline`` <- ``service`` <- here),
so it may import all of them and none of them imports it. Each subcommand imports what it needs
when it runs, so ``graspdb --help`` and the light commands start without JAX or open3d.

    graspdb demo [--out DIR]      the main job: the bundled sample catalog into SQLite, a recording, then Example 3
    graspdb precompute CATALOG --db PATH [--max-poses 4] [--candidates 3000] [--rrd FILE.rrd] [--run-id N]
                                  the batch over a catalog (meshes and stereo captures); :mod:`pipeline.precompute`
    graspdb parts --db PATH [--json]        the part types stored
    graspdb grasps --db PATH PART_ID [--stable-pose K] [--top N] [--json]
    graspdb inspect --db PATH PART_ID [--stable-pose K] [--top N] --out FILE.rrd [--spawn]
    graspdb serve --db PATH [--host 127.0.0.1] [--port 8000] [--token-file F] [--capture-root DIR] ...
                                  the REST service (:mod:`service.app`)
    graspdb example3 [--json] [--K 8] [--mode triples|paper|exact] [--no-optimize]
                                  the paper's Example 3 beside the paper's numbers
    graspdb control-sim [--json] [--db PATH PART_ID] [--mode paper|dither] [--plot FILE.png]
                                  the Sec. 4 force controller, simulated

The commands, flags and JSON forms are contracts: docs/contracts.md, "Command line".
Errors in the input end the command with a one-line message (exit code 2), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from pipeline.precompute import add_arguments as precompute_arguments
from pipeline.precompute import run_reported


def _fmt_vec(v, unit="", nd=2):
    return "(" + ", ".join(f"{x:+.{nd}f}" for x in v) + ")" + (f" {unit}" if unit else "")


def _example3_report(K: int, mode: str, optimize: bool = True) -> dict:
    """The ``example3 --json`` report (docs/contracts.md, Command line): the paper's numbers, ours
    at the initial configuration and, with ``optimize``, after the synthesis."""
    from pipeline.examples import example3_forces, example3_optimized_summary, example3_sensitivity, paper_examples

    r = example3_forces(K=K, mode=mode)
    ours = r["ours"]
    opt = paper_examples()["example_3"]["optimized"]
    paper = dict(
        r["paper"],
        optimized={
            "xi_N": opt["xi_N"],
            "q_s_mm": opt["q_s_mm"],
            "p_m_xz_mm": opt["p_m_xz_mm"],
            "forces_N": opt["forces_N"],
        },
    )
    out = {
        "paper": paper,
        "ours": {
            "initial": ours,
            "optimized": None,
            "optimized_extended": None,
            "optimized_motor_limits": None,
            "optimized_other_cap": None,
        },
        "choices": dict(r["choices"]),
        "sensitivity": example3_sensitivity(K=K, mode=mode),
    }
    if optimize:
        s = example3_optimized_summary(K=K, mode=mode, initial_xi=ours["xi_N"])
        out["ours"]["optimized"] = s["paper_scope"]
        out["ours"]["optimized_extended"] = s["extended"]
        out["ours"]["optimized_motor_limits"] = s["paper_scope_motor_limits"]
        out["ours"]["optimized_other_cap"] = s["paper_scope_other_cap"]
        out["choices"].update(s["choices"])
    return out


def _print_example3(rep: dict) -> None:
    p, o = rep["paper"], rep["ours"]["initial"]
    print("Example 3 (Nakashima et al.), initial configuration: forces only")
    print(
        f"  q_s = {p['q_s_mm']} mm, p_m,xz = {p['p_m_xz_mm']} mm, m = {rep['choices']['mass_kg']} kg, mu = {rep['choices']['mu']}"
    )
    print(f"  {'':28s} {'paper':>10s} {'ours':>10s}")
    print(f"  {'xi [N]':28s} {p['xi_N']:>10.2f} {o['xi_N']:>10.2f}")
    print(f"  {'d_min = V* [N]':28s} {'-':>10s} {o['margin_N']:>10.2f}")
    print(f"  {'d_min*sigma_1..3 [N]':28s} {'-':>10s} {_fmt_vec(o['dmin_sigma_N'])}")
    print(f"  {'  same, lengths in mm':28s} {'-':>10s} {_fmt_vec(o['dmin_sigma_mm_units_N'])}")
    print(f"  {'exact resistance min [N]':28s} {'-':>10s} {o['resist_min_N']:>10.2f}")
    print("  forces f_i [N], mirror axes (paper)  |  ours, mirror axes  |  ours, hand frame")
    for i, L in enumerate("ABCD"):
        print(
            f"   {i} ({L}) {_fmt_vec(p['forces_N'][i], nd=1):>22s}  |  {_fmt_vec(o['forces_part_N'][i], nd=1)}  |  {_fmt_vec(o['forces_hand_N'][i], nd=1)}"
        )
    print("  joint torques tau_2..4 [N·m], f_5 [N]:")
    for i in range(4):
        print(f"   finger {i}: {_fmt_vec(o['torques'][i])}")
    print(
        "  what it depends on: the joint-side limits are inferred (motor torque x gear ratio), and the cap of eq. (28) is a choice:"
    )
    for name, s in rep["sensitivity"].items():
        print(f"   {name:32s} cap {s['mode']!r:9s} tau_max = {s['tau_max_finger0']} -> xi = {s['xi_N']:.2f} N")
    print(f"  choices: {rep['choices']['polyhedron']}; IK branch: {rep['choices']['ik_branch']}")
    print(f"           frames: {rep['choices']['frame_map']}; p_m,y = {rep['choices']['p_m_y_m']} m")
    opt = rep["ours"].get("optimized")
    if not opt:
        return
    po = rep["paper"]["optimized"]
    cols = [
        opt,
        rep["ours"]["optimized_extended"],
        rep["ours"]["optimized_motor_limits"],
        rep["ours"]["optimized_other_cap"],
    ]
    other = cols[3]["mode"]
    lit = rep["sensitivity"]["motor torques as joint limits"]["tau_max_finger0"]
    mm = lambda v: _fmt_vec(np.array(v) * 1e3, nd=1)
    print()
    print("Example 3 optimized (Sec. 3.4: problems (44) and (45) by turns, from the initial values above)")
    print(f"  point set: {rep['choices']['point_set']}")
    print(
        f"  {'':28s} {'paper':>12s} {'ours (paper scope)':>19s} {'ours (+ p_m,y, psi)':>20s} {'motor torques':>15s} {'cap ' + repr(other):>15s}"
    )

    def row(label, paper, fmt):
        print(
            f"  {label:28s} {paper:>12s} {fmt(cols[0]):>19s} {fmt(cols[1]):>20s} {fmt(cols[2]):>15s} {fmt(cols[3]):>15s}"
        )

    row("xi [N]", f"{po['xi_N']:.2f}", lambda c: f"{c['xi_N']:.2f}")
    row("xi gain over initial", f"{po['xi_N'] / rep['paper']['xi_N']:.2f}x", lambda c: f"{c['xi_gain']:.2f}x")
    row("d_min = V* [N]", "-", lambda c: f"{c['margin_N']:.2f}")
    row("q_s [mm]", str(po["q_s_mm"]), lambda c: mm(c["q_s_m"]))
    row("p_m,xz [mm]", str(po["p_m_xz_mm"]), lambda c: mm(c["p_m_xz_m"]))
    row("d_min*sigma max/min", "almost same", lambda c: f"{c['dmin_sigma_ratio']:.3f}")
    row("inside object area", "-", lambda c: str(c["inside_object_area"]))
    row("exact resistance min [N]", "-", lambda c: f"{c['resist_min_N']:.2f}")
    row("grasps evaluated", "-", lambda c: f"{c['grasps_evaluated']:d}")
    print(
        f"  (last two columns, paper scope, each gain from its own initial xi: the joint limits {lit[0]:g} N·m and f5 = {lit[3]:g} N; the cap {other!r} of eq. (28))"
    )
    print(f"  why ours differs from the paper: {rep['choices']['why_gain']}")


def cmd_example3(args) -> int:
    rep = _example3_report(args.K, args.mode, args.optimize)
    if args.json:
        print(json.dumps(rep, indent=2, default=lambda x: np.asarray(x).tolist()))
    else:
        _print_example3(rep)
    return 0


#: The demo's cap on stable poses per part: above what its parts have at >= 1 % (5, the L-bracket's).
DEMO_MAX_POSES = 8


def cmd_demo(args) -> int:
    from pathlib import Path

    from db.store import Store
    from pipeline.precompute import PrecomputeOptions, precompute
    from pipeline.samples import write_sample_catalog

    t0 = time.perf_counter()
    out = Path(args.out)
    cat = write_sample_catalog(out)
    db = out / "grasps.db"
    print(f"graspdb demo: the bundled sample catalog ({cat}) into {db}")
    # every stable pose of every part (symmetric twins merged), so that a part can be picked however it lands
    summary = precompute(cat, db, PrecomputeOptions(max_poses=DEMO_MAX_POSES, yaws=(0.0,), n_candidates=1500))
    print()
    with Store(db, readonly=True) as st:
        for p in st.parts():
            top = st.grasps(p["id"], limit=3)
            cov = p.get("covered_probability", 0.0)
            print(
                f"{p['id']}: {p['stable_poses']} stable poses ({cov:.0%} of landings), {p['grasps']} grasps, status {p['status']}"
            )
            for g in top:
                q = g["quality"]
                print(f"   pose {g['stable_pose']} rank {g['rank']}: xi {q['xi_N']:.2f} N, V* {q['margin_N']:.2f} N, "
                      f"exact resistance {q['resist_min_N']:.1f} N")  # fmt: skip
    print()
    print("and the paper's Example 3 beside the paper:")
    from jaxgrasp.polyhedron import DEFAULT_MODE

    rep = _example3_report(8, DEFAULT_MODE)  # the catalog's polyhedron, as for the grasps above
    _print_example3(rep)
    from pipeline.inspection import write_run_recording

    rrd = write_run_recording(db, out / "demo.rrd")
    print(
        f"recording of the best grasps: {rrd['path']} ({rrd['bytes'] / 1e6:.2f} MB, {rrd['grasps']} grasps of {rrd['parts']} parts, {rrd['seconds']:.1f} s)"
    )
    print(
        f"done in {time.perf_counter() - t0:.1f} s ({summary['failed']} failed parts); inspect with: graspdb grasps --db {db} PART_ID, rerun {rrd['path']}"
    )
    return 1 if summary["failed"] else 0


def cmd_precompute(args) -> int:
    from pipeline.precompute import run_command

    return run_command(args)


def cmd_parts(args) -> int:
    from db.store import Store

    with Store(args.db, readonly=True) as st:
        parts = st.parts()
    if args.json:
        print(json.dumps(parts, indent=2))
    else:
        for p in parts:
            cov = f" ({p['covered_probability']:.0%} of landings)" if "covered_probability" in p else ""
            print(
                f"{p['id']:24s} {p['source']:8s} {p['mass_kg']:8.3f} kg  mu {p['friction']:.2f}  {p['stable_poses']} poses{cov}  {p['grasps']} grasps  {p['status']}"
            )
    return 0


def cmd_grasps(args) -> int:
    from db.store import Store

    with Store(args.db, readonly=True) as st:
        gs = st.grasps(args.part_id, stable_pose=args.stable_pose, limit=args.top)
    if args.json:
        print(json.dumps(gs, indent=2))
    else:
        for g in gs:
            q, rb = g["quality"], g.get("robust")
            robust = (
                f"P(hold) {rb['p_hold']:.3f} ± {rb['p_hold_se']:.3f}  xi_q05 {rb['xi_q05_N']:6.2f} N  " if rb else ""
            )
            print(f"pose {g['stable_pose']} rank {g['rank']:3d}  {robust}xi {q['xi_N']:7.2f} N  V* {q['margin_N']:7.2f} N  "
                  f"resist {q['resist_min_N']:7.1f} N  q_s {[round(x * 1e3, 1) for x in g['prismatic_m']]} mm  (id {g['grasp_id']})")  # fmt: skip
        if not gs:
            print(f"{args.part_id}: no grasps stored")
    return 0


def cmd_inspect(args) -> int:
    from pipeline.inspection import spawn_viewer, viewer_command, write_part_recording

    if args.spawn:
        viewer_command(args.out)  # fail before the work where no viewer can open
    r = write_part_recording(args.db, args.part_id, args.out, stable_pose=args.stable_pose, top=args.top)
    print(
        f"{args.part_id}: {r['grasps']} grasps recorded into {r['path']} ({r['bytes'] / 1e6:.2f} MB, {r['seconds']:.1f} s); open with: rerun {r['path']}"
    )
    if args.spawn:
        spawn_viewer(r["path"])
    return 0


def cmd_serve(args) -> int:
    import os
    from pathlib import Path

    import uvicorn

    from service.app import create_app

    token = os.environ.get("GRASPDB_TOKEN") or None
    if args.token_file:
        token = Path(args.token_file).read_text().strip()
        if not token:
            raise ValueError(f"--token-file {args.token_file}: empty")
    if args.capture_root and not Path(args.capture_root).is_dir():
        raise ValueError(f"--capture-root {args.capture_root}: no such folder")
    if args.catalog_root and not Path(args.catalog_root).is_dir():
        raise ValueError(f"--catalog-root {args.catalog_root}: no such folder")
    app = create_app(
        args.db,
        token=token,
        capture_root=args.capture_root,
        max_body_bytes=args.max_body_bytes,
        min_fitness=args.min_fitness,
        catalog_root=args.catalog_root,
        ray_address=args.ray_address,
        warm=True,  # /readyz says ready once the plan path is compiled and loaded
    )
    print(f"graspdb serve: {args.db} on http://{args.host}:{args.port} (mutations {'need the token' if token else 'disabled: no token'})",
          file=sys.stderr, flush=True)  # fmt: skip
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, access_log=args.access_log)
    return 0


def cmd_control_sim(args) -> int:
    from pipeline import control_sim

    if (args.db is None) != (args.part_id is None):
        raise ValueError("--db and PART_ID: give both (a stored grasp) or neither (Example 3)")
    if args.stable_pose is not None and args.db is None:
        raise ValueError("--stable-pose: needs --db PATH PART_ID")
    if not 0 <= args.friction_share < 1:
        raise ValueError(f"--friction-share: must be in [0, 1), got {args.friction_share}")
    grasp = (
        control_sim.stored_grasp(args.db, args.part_id, args.stable_pose) if args.db else control_sim.example3_grasp()
    )
    rep, res = control_sim.run(grasp, trials=args.trials, duration_s=args.duration, friction_share=args.friction_share, seed=args.seed,
                               mode=args.mode)  # fmt: skip
    if args.plot:
        what = "the paper's controller" if args.mode == "paper" else "with torque dither"
        control_sim.plot(
            res,
            grasp,
            args.plot,
            title=f"Sec. 4 force control ({what}), trial 0 of {args.trials}, friction up to {args.friction_share:.0%} of tau_max; dashed = f_d",
        )
        rep["plot"] = args.plot
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    e = rep["estimation"]
    print(
        f"Sec. 4 force control, simulated ({'the paper' + chr(39) + 's controller' if rep['mode'] == 'paper' else 'with torque dither'}): {rep['grasp']}"
    )
    print(f"  {rep['trials']} trials x 4 fingers, {rep['duration_s']:.0f} s at 1 kHz, joint friction up to {rep['friction_share']:.0%} of tau_max"
          + (", forces averaged over one dither period" if rep["mode"] == "dither" else ""))  # fmt: skip
    print(f"  controlled force f^ within 5 % of f_d after: median {rep['settle_s']:.2f} s, p90 {rep['settle_s_p90']:.2f} s, "
          f"max {rep['settle_s_max']:.2f} s ({rep['settled_share']:.0%} of trials settled)")  # fmt: skip
    print(f"  final |f^ - f_d|/|f_d|, max over trials and fingers: {rep['final_error_rel']:.2e}")
    print(f"  estimation error |f - f^|/|f_d| at the end: median {e['est_error_rel_median']:.3f}, max {e['est_error_rel_max']:.3f}; "
          f"per finger max {_fmt_vec(e['est_error_rel_max_per_finger'], nd=3)}")  # fmt: skip
    print(
        f"    (a priori bound |(J^T)^+| w, per finger max {_fmt_vec(e['bound_rel_max_per_finger'], nd=2)}; all within: {e['within_bound']})"
    )
    print(
        f"  true force f within 5 % of f_d until the end in {rep['true_within_5pct_share']:.0%} of trials (after: median {rep['settle_s_true']:.2f} s, "
        f"max {rep['settle_s_true_max']:.2f} s; final max error {e['true_error_rel_max']:.3f})"
    )
    rp = rep["ripple"]
    print(
        f"  ripple of the instantaneous f (peak-to-peak over the last second)/|f_d|: median {rp['ripple_rel_median']:.3f}, max {rp['ripple_rel_max']:.3f}"
    )
    print(
        f"  simulated in {rep['sim_seconds']:.1f} s ({rep['steps_per_s'] / 1e6:.2f} M finger-steps/s)"
        + (f"; plot: {args.plot}" if args.plot else "")
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="graspdb", description="Grasp database for a four-fingered hand (Nakashima et al.)."
    )
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the main job on the built-in default (the sample catalog, then Example 3)")
    d.add_argument(
        "--out", default="graspdb-demo", help="folder for the sample catalog and its database (default ./graspdb-demo)"
    )
    d.set_defaults(func=cmd_demo)
    e = sub.add_parser("example3", help="reproduce the paper's Example 3 beside the paper's numbers")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.add_argument("--K", type=int, default=8, help="friction-cone edges (default 8)")
    from jaxgrasp.polyhedron import MODES
    from pipeline.examples import EXAMPLE3_MODE

    e.add_argument(
        "--mode",
        choices=MODES,
        default=EXAMPLE3_MODE,
        help=f"constraint polyhedron: eq. (28) as printed (printed), its hull cap (hull) or exact (default {EXAMPLE3_MODE}: it reproduces the paper)",
    )
    e.add_argument(
        "--no-optimize", dest="optimize", action="store_false", help="forces at the initial configuration only"
    )
    e.set_defaults(func=cmd_example3)
    p = sub.add_parser("precompute", help="run the batch over a catalog into a grasp database")
    precompute_arguments(p)
    p.set_defaults(func=cmd_precompute)
    q = sub.add_parser("parts", help="list the part types in a grasp database")
    q.add_argument("--db", required=True)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_parts)
    g = sub.add_parser("grasps", help="list a part's ranked grasps")
    g.add_argument("--db", required=True)
    g.add_argument("part_id")
    g.add_argument("--stable-pose", type=int, default=None)
    g.add_argument("--top", type=int, default=None)
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=cmd_grasps)
    r = sub.add_parser("inspect", help="write a rerun recording (.rrd) of a part's best grasps")
    r.add_argument("--db", required=True)
    r.add_argument("part_id")
    r.add_argument("--stable-pose", type=int, default=None, help="only this stable pose (default: all, best xi first)")
    r.add_argument("--top", type=int, default=5, help="grasps recorded (default 5)")
    r.add_argument("--out", required=True, help="the .rrd file to write")
    r.add_argument(
        "--spawn", action="store_true", help="then open it in the rerun viewer (needs one installed and a display)"
    )
    r.set_defaults(func=cmd_inspect)
    v = sub.add_parser("serve", help="serve the REST API (v1) over a grasp database")
    v.add_argument("--db", required=True, help="SQLite file (must exist)")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: loopback only)")
    v.add_argument("--port", type=int, default=8000)
    v.add_argument("--token-file", default=None, help="file holding the token for mutations (default: $GRASPDB_TOKEN)")
    v.add_argument("--capture-root", default=None, help="folder under which plan requests may name stereo captures")
    v.add_argument("--catalog-root", default=None,
                   help="folder that run requests' catalogs must lie in (default: any file the server can read)")  # fmt: skip
    v.add_argument("--ray-address", default=None, help="Ray cluster for runs with executor ray (default: a local Ray)")
    v.add_argument("--max-body-bytes", type=int, default=64 * 1024, help="request body limit (default 64 KiB)")
    v.add_argument(
        "--min-fitness",
        type=float,
        default=0.8,
        help="smallest localization fitness accepted for a capture plan (default 0.8)",
    )
    v.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    v.add_argument("--no-access-log", dest="access_log", action="store_false")
    v.set_defaults(func=cmd_serve)
    c = sub.add_parser("control-sim", help="simulate the Sec. 4 force controller on a stored or the Example 3 grasp")
    c.add_argument("--db", default=None, help="grasp database (with PART_ID); default: the Example 3 grasp")
    c.add_argument("part_id", nargs="?", default=None)
    c.add_argument("--stable-pose", type=int, default=None)
    c.add_argument(
        "--trials", type=int, default=128, help="random plants (friction, stiffness) in one batch (default 128)"
    )
    c.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default 10: the paper waits 10 s)")
    c.add_argument(
        "--friction-share", type=float, default=0.2, help="joint friction bound as a share of tau_max (default 0.2)"
    )
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--mode",
        choices=("paper", "dither"),
        default="paper",
        help="paper: the paper's controller (default); dither: with a torque dither so the true force converges despite stiction",
    )
    c.add_argument("--plot", default=None, metavar="FILE.png", help="write force against time of trial 0")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_control_sim)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run one ``graspdb`` command (``argv`` default: the process's); returns its exit code:
    0, 1 (the command ran but a part failed), 2 (bad input, one line on stderr), 130 (Ctrl-C)."""
    args = build_parser().parse_args(argv)
    return run_reported(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
