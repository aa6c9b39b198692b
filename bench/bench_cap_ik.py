"""Benchmark: the hull cap and the closed-form IK against their previous formulations, in one process.

Two kernels dominated the synthesis's traced work on the CPU: the hull cap of every IK branch's
constraint polyhedron (``jaxgrasp.polyhedron._cap_hull_one``, inside ``finger_constraints``) and
the IK of the reachable-area rasters (``jaxgrasp.kinematics._ik``, 16k contacts a raster).
Each is timed here against the formulation it replaced, written out below as the baseline:

* cap: ``lax.top_k`` over the C(K, 3) triple scores and the plane test as a (K, 3) @ (3, T)
  product per branch (before 6a2b772); the current one takes the first K - 2 canonical triples
  by a running count and writes the test out. The rows must be bitwise equal.
* IK: the branches and the validity checks (Z5·n, X5·n, the FK round trip) from sin/cos of
  the solved angles (before 0ab1ee8: ``jnp.cos``/``jnp.sin``, ``_frames``, ``_fk``); the
  current one takes them from the quotients and square roots the angles come from. The validity must be
  the same and the joints equal to rounding (reported).

Inputs are random: 8,192 branches (normals, friction 0.2-1.2, Jacobians, torque caps, some
with every tip clipped or one joint only) per K, and one raster window of the sample hand
plus 200,000 random contacts per finger for the IK's agreement. Best of ``--repeat`` calls,
the two formulations alternated.

    python bench/bench_cap_ik.py [--repeat 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _baseline_cap(tips, K):
    """The hull cap before 6a2b772 (lax.top_k selection, matmul plane test)."""
    import jax
    import jax.numpy as jnp

    from jaxgrasp.polyhedron import _triple_planes

    w, d, ok, tri, scale = _triple_planes(tips, K)
    h = tips @ w.T - d[None, :]
    tol = 1e-9 * scale
    valid = ok & jnp.all(h <= tol, axis=0)
    on_plane = jnp.abs(h) <= tol
    idx = jnp.arange(K)[:, None]
    member = (idx == tri[None, :, 0]) | (idx == tri[None, :, 1]) | (idx == tri[None, :, 2])
    lower = idx < tri[None, :, 2]
    canonical = valid & ~jnp.any(on_plane & ~member & lower, axis=0)
    score = jnp.where(canonical, 0, 1) * len(tri) + jnp.arange(len(tri))
    _, pick = jax.lax.top_k(-score, K - 2)
    keep = canonical[pick]
    return jnp.where(keep[:, None], w[pick], 0.0), jnp.where(keep, d[pick], jnp.inf)


def _baseline_branches(F, p, n, q1):
    """The branches before 0ab1ee8: cos/sin of each solved angle."""
    import jax.numpy as jnp

    from jaxgrasp.kinematics import _frames, _safe_acos, _safe_atan2, _safe_norm, _unit, _wrap

    p = jnp.asarray(p)
    n = _unit(jnp.asarray(n))
    q1 = jnp.asarray(q1, dtype=p.dtype)
    batch = jnp.broadcast_shapes(p.shape[:-1], n.shape[:-1], q1.shape)
    p = jnp.broadcast_to(p, batch + (3,))
    n = jnp.broadcast_to(n, batch + (3,))
    q1 = jnp.broadcast_to(q1, batch)

    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    dz = pz - q1
    r = _safe_norm(jnp.stack([px, dz], axis=-1))
    arg2 = F.z45 / jnp.where(r > 0, r, 1.0)
    ok2 = (r > 0) & (jnp.abs(arg2) <= 1.0)
    psi2 = _safe_atan2(px, -dz)
    sign = jnp.array([1.0, -1.0])
    q2 = _wrap(psi2[..., None] + sign * _safe_acos(arg2)[..., None])  # (…, 2)

    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    w = nx[..., None] * c2 + nz[..., None] * s2
    ny2 = ny[..., None]
    q34 = _safe_atan2(-F.s * ny2, F.s * w)  # (…, 2)
    c34, s34 = jnp.cos(q34), jnp.sin(q34)
    a = c2 * px[..., None] + s2 * dz[..., None]
    yy = py[..., None] - F.z12
    l = a * c34 - yy * s34 - F.y45
    R = jnp.hypot(F.x34, F.y34)
    beta = jnp.arctan2(F.x34, F.y34)
    arg4 = l / R
    ok4 = jnp.abs(arg4) <= 1.0
    q4 = _wrap(-beta + sign * _safe_acos(arg4)[..., None])  # (…, 2, 2)
    q3 = _wrap(q34[..., None] - q4)
    q5 = (a * s34 + yy * c34)[..., None] - F.x34 * jnp.cos(q4) - F.y34 * jnp.sin(q4) - F.x45

    shp = batch + (2, 2)
    q = jnp.stack(
        [jnp.broadcast_to(q1[..., None, None], shp), jnp.broadcast_to(q2[..., None], shp), q3, q4, q5], axis=-1
    ).reshape(batch + (4, 5))
    ok = (jnp.broadcast_to(ok2[..., None, None], shp) & jnp.broadcast_to(ok4[..., None], shp)).reshape(batch + (4,))
    _, z5 = _frames(F, q)
    z5n = jnp.sum(z5 * n[..., None, :], axis=-1)
    return q, ok, z5n, n, p


def _baseline_ik(F, p, n, q1):
    """_ik with its checks from sin/cos of the solved angles (before 0ab1ee8)."""
    import jax.numpy as jnp

    from jaxgrasp.kinematics import IK_TOL, IKSolution, _fk, _frames, _safe_norm

    q, ok, z5n, n, p = _baseline_branches(F, p, n, q1)
    tol = IK_TOL
    in_lim = jnp.all((q >= F.lo - tol) & (q <= F.hi + tol), axis=-1)
    q34_ok = jnp.abs(q[..., 2] + q[..., 3]) <= F.q34_max + tol
    x5, _ = _frames(F, q)
    x5n = jnp.sum(x5 * n[..., None, :], axis=-1)
    resid = _safe_norm(_fk(F, q) - p[..., None, :])
    valid = (
        ok & in_lim & q34_ok & (jnp.abs(x5n) <= tol) & (z5n >= F.cos_tb - 1e-12) & (resid <= tol)
        & jnp.all(jnp.isfinite(q), axis=-1) & (_safe_norm(n) > 0)[..., None]
    )  # fmt: skip
    return IKSolution(q=jnp.where(valid[..., None], q, 0.5 * (F.lo + F.hi)), valid=valid)


def _best(fns: dict, args, repeat: int) -> dict:
    import jax

    for f in fns.values():
        jax.block_until_ready(f(*args))
    best = dict.fromkeys(fns, np.inf)
    for _ in range(repeat):
        for name, f in fns.items():  # alternated
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def bench_cap(repeat: int) -> list[dict]:
    import jax

    from jaxgrasp import polyhedron as PH

    rng = np.random.default_rng(0)
    N = 8192
    n = rng.normal(size=(N, 3))
    mu = rng.uniform(0.2, 1.2, N)
    JT = rng.normal(0.0, 0.05, (N, 4, 3))
    JT[:500] = 0.0  # every tip clipped: one cap plane
    JT[500:1000, 1:] = 0.0  # one joint loaded
    tau = np.abs(rng.normal(1.0, 0.2, (N, 4)))
    rows = []
    for K in (4, 6, 8, 12):
        cur = jax.jit(jax.vmap(lambda *a, K=K: PH._hull_one(*a, K)))
        base = jax.jit(jax.vmap(lambda *a, K=K: PH._capped_one(*a, K, _baseline_cap)))
        A0, b0 = (np.asarray(x) for x in base(n, mu, JT, tau))
        A1, b1 = (np.asarray(x) for x in cur(n, mu, JT, tau))
        t = _best({"baseline": base, "current": cur}, (n, mu, JT, tau), repeat)
        rows.append({"K": K, "branches": N, "baseline_ms": t["baseline"] * 1e3, "current_ms": t["current"] * 1e3,
                     "bitwise_equal": bool(np.array_equal(A0, A1) and np.array_equal(b0, b1))})  # fmt: skip
    return rows


def bench_ik(repeat: int) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxgrasp as jg
    from jaxgrasp import kinematics as KN
    from jaxgrasp import reach

    hand = jg.paper_hand()
    agree = []
    rng = np.random.default_rng(1)
    for i in range(4):
        F = KN._finger(hand, i)
        lo, hi = np.asarray(F.lo), np.asarray(F.hi)
        q = rng.uniform(lo - 0.05, hi + 0.05, (200_000, 5))
        if i >= 2:
            q[:, 0] = 0.0
        p = np.asarray(KN._fk(F, q))
        x5, z5 = (np.asarray(a) for a in KN._frames(F, q))
        tilt = rng.uniform(size=(len(q), 1)) < 0.5
        nrm = z5 + rng.normal(0.0, 0.3, z5.shape) * tilt
        nrm = nrm - np.sum(nrm * x5, -1, keepdims=True) * x5 * (rng.uniform(size=(len(q), 1)) < 0.8)
        p = p + rng.normal(0.0, 0.003, p.shape) * (rng.uniform(size=(len(p), 1)) < 0.3)
        a = jax.jit(_baseline_ik)(F, p, nrm, q[:, 0])
        b = jax.jit(KN._ik)(F, p, nrm, q[:, 0])
        va, vb = np.asarray(a.valid), np.asarray(b.valid)
        dq = np.abs(np.asarray(a.q) - np.asarray(b.q))[va & vb]
        agree.append({"finger": i, "contacts": len(q), "valid_share": float(va.mean()),
                      "validity_differs": int((va != vb).sum()), "max_dq": dq.max(axis=0).tolist()})  # fmt: skip
    w = reach.raster_window(hand, 2, np.array([0.0, 0.25, 0.05]), np.array([0.0, 0.0, -1.0]))

    def raster(ik):
        def run(hand, i, X, Z, y_h, n_h):
            F = KN._finger(hand, i)
            R, o = hand.R_h_i0[i], hand.p_h_i0[i]
            P = jnp.stack(jnp.broadcast_arrays(X[:, None], y_h, Z[None, :]), axis=-1)
            return jnp.any(ik(F, (P - o) @ R, n_h @ R, jnp.zeros((), P.dtype)).valid, axis=-1)

        from jaxgrasp._jax import NO_YNN

        return jax.jit(run, compiler_options=NO_YNN)

    args = (hand, np.int32(w.finger), w.X, w.Z, np.float64(w.y_h), w.n_h)
    t = _best({"baseline": raster(_baseline_ik), "current": raster(KN._ik)}, args, repeat)
    return {"agreement": agree, "raster_cells": len(w.X) * len(w.Z), "raster_baseline_ms": t["baseline"] * 1e3,
            "raster_current_ms": t["current"] * 1e3}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache()
    cap = bench_cap(args.repeat)
    print("| K | branches | baseline [ms] | current [ms] | ratio | bitwise equal |\n|---|---|---|---|---|---|")
    for r in cap:
        print(f"| {r['K']} | {r['branches']} | {r['baseline_ms']:.1f} | {r['current_ms']:.1f} | "
              f"{r['baseline_ms'] / r['current_ms']:.2f} | {r['bitwise_equal']} |")  # fmt: skip
    ik = bench_ik(args.repeat)
    for a in ik["agreement"]:
        print(f"IK finger {a['finger']}: {a['contacts']} contacts, {a['valid_share']:.1%} of branches valid, "
              f"validity differs on {a['validity_differs']}, max |dq| {np.array(a['max_dq'])}")  # fmt: skip
    print(f"raster IK mask ({ik['raster_cells']} cells): baseline {ik['raster_baseline_ms']:.2f} ms, current "
          f"{ik['raster_current_ms']:.2f} ms ({ik['raster_baseline_ms'] / ik['raster_current_ms']:.2f}x)")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"cap": cap, "ik": ik}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
