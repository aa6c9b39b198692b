"""Pick time (issue 16): plans from stereo captures of parts dropped in the bucket, on a warm server.

The problem: the cell asks for a plan per pick and waits. This benchmark renders captures with
the project's stereo rig (:mod:`pipeline.stereo_render`, 3 views of 1024 x 768) of sample parts
(:mod:`pipeline.samples`) each dropped in one of its stable poses drawn by probability (every
pose trimesh finds, twins included), with a random yaw and a random place on the floor; it
builds their grasp database (every pose >= 1 %), starts ``graspdb serve`` (uvicorn) and asks
for a plan per capture and per true pose. It reports:

* the share of captures planned, and per planned capture the largest distance of a planned
  contact to the true surface at the true pose (symmetry-proof: a box seen 180° turned is the
  same box) and |hand_pose ∘ object_in_hand − object_pose|;
* client-side latency p50 / p95 of capture plans and of pose plans (the first request after
  /readyz included), the server's seconds per stage (``timings_s``);
* with ``--before``: the previous pick path's stages in this process, interleaved with the new
  one on the same captures (the batch's full-resolution capture defaults and the blind 6-DoF
  FPFH + RANSAC registration :func:`service.localize.localize`);
* the load average of the machine.

    PYTHONPATH=$PWD python bench/bench_pick.py [--out DIR] [--captures 24] [--candidates 800] [--before 6]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PARTS = {  # the sample parts dropped (catalog entries of pipeline.samples.CATALOG)
    "housing-box": "{id: housing-box, mesh: housing-box.stl, unit: mm, mass_kg: 0.9, friction: 1.2}",
    "l-bracket": "{id: l-bracket, mesh: l-bracket.stl, unit: mm, density_kg_m3: 7850, friction: 0.8}",
    "flanged-sleeve": "{id: flanged-sleeve, mesh: flanged-sleeve.stl, unit: mm, mass_kg: 0.6, friction: 1.0}",
}


def _rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def meshes_m() -> dict:
    """The parts' meshes in Σ_m [m] (origin at the centre of mass, as pipeline.mesh loads them)."""
    from pipeline.samples import sample_meshes

    out = {}
    for k, m in sample_meshes().items():
        if k in PARTS:
            m.apply_scale(1e-3)
            m.apply_translation(-m.center_mass)
            out[k] = m
    return out


def build(out: Path, candidates: int) -> Path:
    """The parts' catalog and grasp database (every stable pose >= 1 %; the batch's yaws and
    fallback yaws, as ``graspdb precompute`` stores them)."""
    from pipeline.precompute import PrecomputeOptions, precompute
    from pipeline.samples import sample_meshes

    out.mkdir(parents=True, exist_ok=True)
    for k, m in sample_meshes().items():
        if k in PARTS:
            m.export(out / f"{k}.stl")
    (out / "catalog.yaml").write_text("hand: paper\nparts:\n" + "".join(f"  - {v}\n" for v in PARTS.values()))
    t = time.perf_counter()
    s = precompute(out / "catalog.yaml", out / "grasps.db",
                   PrecomputeOptions(max_poses=16, n_candidates=candidates), out=sys.stderr)  # fmt: skip
    print(f"database: {len(s['parts'])} parts, {s['failed']} failed, {time.perf_counter() - t:.0f} s", flush=True)
    return out / "grasps.db"


def drops(n: int, seed: int) -> list[dict]:
    """n drops: part (round robin), pose drawn by its probability, yaw, place; the true pose."""
    import trimesh

    rng = np.random.default_rng(seed)
    ms = meshes_m()
    names = list(PARTS)
    stable = {k: trimesh.poses.compute_stable_poses(m, center_mass=np.zeros(3)) for k, m in ms.items()}
    out = []
    for i in range(n):
        k = names[i % len(names)]
        T, p = stable[k]
        j = int(rng.choice(len(p), p=np.asarray(p) / np.sum(p)))
        R = _rz(rng.uniform(0, 2 * np.pi)) @ np.asarray(T[j])[:3, :3]
        zmin = float((ms[k].vertices @ R.T)[:, 2].min())
        pose = np.eye(4)
        pose[:3, :3] = R
        pose[:3, 3] = [rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), -zmin]
        out.append(
            {"part": k, "pose_index": j, "probability": float(p[j]), "pose": pose, "folder": f"cap-{i:02d}-{k}-s{seed}"}
        )
    return out


def render(root: Path, items: list[dict]) -> None:
    from pipeline.stereo_render import render_capture

    ms = meshes_m()
    for it in items:
        d = root / it["folder"]
        if not (d / "ground_truth.yaml").is_file():
            render_capture(ms[it["part"]], it["pose"], d, seed=int(it["folder"][4:6]))


def contact_error(plan: dict, mesh, pose) -> float:
    import trimesh

    X = np.asarray(plan["contacts_arm_m"])
    Xm = (X - pose[:3, 3]) @ pose[:3, :3]
    return float(np.abs(trimesh.proximity.signed_distance(mesh, Xm)).max())


def compose_error(plan: dict) -> float:
    R_ah, p_ah = np.asarray(plan["hand_pose"]["rotation"]), np.asarray(plan["hand_pose"]["position_m"])
    oih = plan["grasp"]["object_in_hand"]
    R, p = R_ah @ np.asarray(oih["rotation"]), R_ah @ np.asarray(oih["position_m"]) + p_ah
    op = plan["object_pose"]
    return float(max(np.abs(R - np.asarray(op["rotation"])).max(), np.abs(p - np.asarray(op["position_m"])).max()))


def serve(db: Path, captures: Path, port: int):
    import httpx

    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    cmd = [sys.executable, "-m", "graspdb", "serve", "--db", str(db), "--capture-root", str(captures),
           "--port", str(port), "--log-level", "warning"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    url = f"http://127.0.0.1:{port}"
    t0 = time.perf_counter()
    while True:
        try:
            if httpx.get(url + "/readyz", timeout=2.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.perf_counter() - t0 > 900:
            proc.kill()
            raise SystemExit("the server did not become ready")
        time.sleep(0.2)
    return proc, url, time.perf_counter() - t0


def before_after(root: Path, db: Path, items: list[dict], n: int) -> dict:
    """Stage seconds of the previous pick path and of the new one, interleaved per capture."""
    from db.store import Store
    from pipeline.capture import CaptureOptions, load_capture
    from service.app import PICK_CAPTURE_ARGS
    from service.localize import ModelCache, localize, localize_part

    cache, rows = ModelCache(), {"before": [], "after": []}
    with Store(db, readonly=True) as st:
        geos = {k: (st.geometry(k), st.stable_poses(k)) for k in PARTS}
    for it in items[:n]:
        geo, poses = geos[it["part"]]
        model = cache.get(it["part"]) or cache.put(it["part"], geo, poses)
        d = root / it["folder"]
        t = time.perf_counter()
        c = load_capture(d, opt=CaptureOptions())
        t1 = time.perf_counter()
        localize(geo["points"], geo["normals"], c.points_world, c.normals_world)
        t2 = time.perf_counter()
        rows["before"].append(
            {**{k: v for k, v in c.stats["seconds"].items()}, "capture_s": t1 - t, "localize_s": t2 - t1}
        )
        t = time.perf_counter()
        c = load_capture(d, opt=CaptureOptions(**PICK_CAPTURE_ARGS))
        t1 = time.perf_counter()
        localize_part(model, c.points_world, c.normals_world, c.floor)
        t2 = time.perf_counter()
        rows["after"].append(
            {**{k: v for k, v in c.stats["seconds"].items()}, "capture_s": t1 - t, "localize_s": t2 - t1}
        )
    return {k: {s: float(np.median([r[s] for r in v])) for s in v[0]} for k, v in rows.items() if v}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/bench-pick")
    ap.add_argument("--captures", type=int, default=24)
    ap.add_argument("--candidates", type=int, default=800)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--pose-repeats", type=int, default=4, help="pose plans per capture's true pose")
    ap.add_argument("--before", type=int, default=0, help="captures on which to time the previous path too")
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--parts", default=",".join(PARTS), help="comma-separated subset of the parts dropped")
    ap.add_argument("--skip-build", action="store_true", help="use the database already in --out as it is")
    args = ap.parse_args(argv)
    import httpx

    out = Path(args.out)
    for k in [k for k in PARTS if k not in args.parts.split(",")]:
        PARTS.pop(k)
    db = out / "grasps.db" if args.skip_build else build(out, args.candidates)
    items = drops(args.captures, args.seed)
    render(out / "captures", items)
    ms = meshes_m()
    load0 = os.getloadavg()
    proc, url, ready_s = serve(db, out / "captures", args.port)
    res = []
    try:
        with httpx.Client(base_url=url, timeout=120.0) as c:
            for it in items:  # the first request after /readyz is the first of these
                t = time.perf_counter()
                r = c.post("/v1/plan", json={"part_id": it["part"], "capture": {"folder": it["folder"]}})
                dt = time.perf_counter() - t
                row = {"part": it["part"], "pose_index": it["pose_index"], "probability": it["probability"],
                       "status": r.status_code, "seconds": dt}  # fmt: skip
                body = r.json()
                if r.status_code == 200:
                    row.update(contact_m=contact_error(body, ms[it["part"]], it["pose"]), compose=compose_error(body),
                               timings=body["timings_s"], method=body["localization"]["method"],
                               fitness=body["localization"]["fitness"])  # fmt: skip
                else:
                    row["detail"] = body.get("detail")
                res.append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "timings"}), flush=True)
            pose_s = []
            for _ in range(args.pose_repeats):
                for it in items:
                    P = it["pose"]
                    body = {
                        "part_id": it["part"],
                        "object_pose": {"position_m": P[:3, 3].tolist(), "rotation": P[:3, :3].tolist()},
                    }
                    t = time.perf_counter()
                    r = c.post("/v1/plan", json=body)
                    pose_s.append((time.perf_counter() - t, r.status_code))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    load1 = os.getloadavg()
    ok = [r for r in res if r["status"] == 200]
    cap_s = [r["seconds"] for r in res]
    stages = {}
    for r in ok:
        for k, v in r["timings"].items():
            stages.setdefault(k, []).append(v)
    summary = {
        "captures": len(res),
        "planned": len(ok),
        "planned_share": len(ok) / max(1, len(res)),
        "contact_error_max_m": max((r["contact_m"] for r in ok), default=None),
        "compose_error_max": max((r["compose"] for r in ok), default=None),
        "methods": {m: sum(r["method"] == m for r in ok) for m in {r["method"] for r in ok}},
        "capture_plan_s": {
            "p50": float(np.quantile(cap_s, 0.5)),
            "p95": float(np.quantile(cap_s, 0.95)),
            "first": cap_s[0],
        },
        "pose_plan_s": {
            "p50": float(np.quantile([s for s, _ in pose_s], 0.5)),
            "p95": float(np.quantile([s for s, _ in pose_s], 0.95)),
            "first": pose_s[0][0],
            "ok": sum(c == 200 for _, c in pose_s),
            "n": len(pose_s),
        },  # fmt: skip
        "stages_median_s": {k: float(np.median(v)) for k, v in stages.items()},
        "ready_after_s": ready_s,
        "refused": [
            {k: r[k] for k in ("part", "pose_index", "probability", "status", "detail")}
            for r in res
            if r["status"] != 200
        ],
        "loadavg_start": load0,
        "loadavg_end": load1,
        "cpus": os.cpu_count(),
    }
    if args.before:
        summary["before_after_median_s"] = before_after(out / "captures", db, items, args.before)
        summary["loadavg_after_before"] = os.getloadavg()
    print(json.dumps(summary, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "rows": res}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
