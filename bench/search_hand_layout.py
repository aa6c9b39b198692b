"""Search the hand-layout choices the paper leaves open against Examples 1 and 3 (not run in CI).

Fig. 5 (the frame configuration) is missing, so the position of the finger bases in Σ_h, θ̄,
the q3 range and the object heights p_m,y are free. This script grids them and reports, for
each candidate reading, the best "margin" with which ALL FOUR contacts of Example 1 (q11 = q21
= 0) and of Example 3's initial configuration (q_s = 0) have a valid IK branch.

Margin of one contact = the best branch's min of: θ̄ - tilt(Z5, n) [deg], the q2, q3, q4 slacks
to their limits [deg], pi/2 - |q3 + q4| [deg] and the q5 slack [mm] (1 mm counted as 1 deg).
The grasp's margin is the min over its 4 contacts; the search maximizes the min over both
examples. The layout is parameterized by the q2-axis position (X0, Z0) of finger 0 in Σ_h; the
others follow from L1 and L2_min (see jaxgrasp/data/paper_hand.yaml).

With ``--xi0`` it instead screens ξ at Example 3's initial configuration over EVERY layout of
the grid that reaches its four contacts (any θ̄ up to 75°, any p_m,y), with the default
(geared) joint limits: does some base layout put the initial pose in the paper's regime
(ξ_0 = 7.1 N)? (Issue 3; the answer is in bench/README.md.)

Usage:  python bench/search_hand_layout.py [--examples PATH/examples.json] [--xi0]
Takes about a minute on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxgrasp import kinematics as K
from jaxgrasp.hand import paper_hand
from pipeline.examples import EXAMPLE_R_HM

DEG = np.pi / 180
# The values chosen from this search (written into jaxgrasp/data/paper_hand.yaml).
THETA_BAR_DEG = 40
Q3_DEG = 120
X0_CHOSEN, Z0_CHOSEN = 0.018, -0.050
# Rotations Σ_i0 -> Σ_h: fingers 0, 1 and fingers 2, 3 (columns x_b, y_b, z_b).
R_OURS = (np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float), np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float))
# The brief's first reading: x_b = +Z_h, z_b = -X_h for fingers 0, 1; fingers 3, 2 at -X_h.
R_BRIEF = (np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float), np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float))
R_HM_PAPER = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0]], float)  # as printed (a reflection)


def default_examples() -> Path:
    env = os.environ.get("GRASPDB_SEED")
    cands = [Path(env) / "examples.json"] if env else []
    root = Path(__file__).resolve().parent.parent
    cands += [root / "shared" / "seed" / "examples.json", root.parent / "shared" / "seed" / "examples.json"]
    for c in cands:
        if c.exists():
            return c
    raise SystemExit("examples.json not found: pass --examples or set GRASPDB_SEED")


@dataclasses.dataclass
class Reading:
    name: str
    R01: np.ndarray
    R23: np.ndarray
    dx23: float  # X offset of fingers 3/2 from fingers 0/1 at q1 = 0
    dz1: float  # Z offset of finger 1 from finger 0
    R_hm: np.ndarray
    p_m_xz_mm: dict  # example -> (x, z) in Σ_h


def hand_for(reading: Reading, X0: float, Z0: float, theta_bar_deg: float, q3_deg: float):
    h = paper_hand()
    R = np.stack([reading.R01, reading.R01, reading.R23, reading.R23])
    o = np.array(
        [[X0, 0, Z0], [X0, 0, Z0 + reading.dz1], [X0 + reading.dx23, 0, Z0 + reading.dz1], [X0 + reading.dx23, 0, Z0]]
    )
    lo, hi = np.array(h.q_lower), np.array(h.q_upper)
    lo[:, 2], hi[:, 2] = -q3_deg * DEG, q3_deg * DEG
    return dataclasses.replace(
        h,
        R_h_i0=jnp.asarray(R),
        p_h_i0=jnp.asarray(o),
        theta_bar=jnp.full(4, theta_bar_deg * DEG),
        q_lower=jnp.asarray(lo),
        q_upper=jnp.asarray(hi),
    )


def example_arrays(ex: dict, key: str, R_hm: np.ndarray):
    e = ex[key]
    c = np.array([e["contacts_m_mm"][k] for k in "ABCD"], float) / 1000.0
    n = np.array([e["normals_m"][k] for k in "ABCD"], float)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return c @ R_hm.T, n @ R_hm.T


def contact_margins(hand, i, p_i0, n_i0):
    """(…, 4) margin per branch (deg or mm), -inf where not solvable. p_i0 (…, 3), n_i0 (3,)."""
    F = K._finger(hand, i)
    q, ok, z5n, _, _, _ = K._ik_branches(F, p_i0, n_i0, 0.0)
    slack = jnp.minimum(q - F.lo, F.hi - q)
    tilt = jnp.degrees(jnp.arccos(jnp.clip(z5n, -1.0, 1.0)))
    parts = jnp.stack(
        [
            jnp.degrees(hand.theta_bar[i]) - tilt,
            jnp.degrees(slack[..., 1]),
            jnp.degrees(slack[..., 2]),
            jnp.degrees(slack[..., 3]),
            jnp.degrees(F.q34_max - jnp.abs(q[..., 2] + q[..., 3])),
            slack[..., 4] * 1000.0,
        ],
        axis=-1,
    )
    return jnp.where(ok, jnp.min(parts, axis=-1), -jnp.inf), parts, q


def grid_margin(hand, c_h, n_h, p_m_xz, dX, dZ, pmy):
    """Margin (nX, nZ, nY) of one example over shifts (dX, dZ) of the whole layout and p_m,y."""
    m = jnp.inf
    for i in range(4):
        R, o = hand.R_h_i0[i], hand.p_h_i0[i]
        p_h = (
            jnp.array([p_m_xz[0], 0.0, p_m_xz[1]])
            + c_h[i]
            + jnp.stack(jnp.broadcast_arrays(-dX[:, None, None], pmy[None, None, :], -dZ[None, :, None]), -1)
        )
        p_i0 = (p_h - o) @ R
        mi, _, _ = contact_margins(hand, i, p_i0, R.T @ n_h[i])
        m = jnp.minimum(m, jnp.max(mi, axis=-1))
    return m


_grid = jax.jit(grid_margin)


def report_grasp(hand, c_h, n_h, p_m):
    rows = []
    for i in range(4):
        R, o = np.asarray(hand.R_h_i0[i]), np.asarray(hand.p_h_i0[i])
        p_i0 = (p_m + c_h[i] - o) @ R
        mi, parts, q = contact_margins(hand, i, jnp.asarray(p_i0), jnp.asarray(R.T @ n_h[i]))
        k = int(jnp.argmax(mi))
        p = np.asarray(parts[k])
        rows.append(
            f"    finger {i}: branch {k}, q2..q4 = {np.round(np.degrees(np.asarray(q[k, 1:4])), 1)} deg, "
            f"q5 = {1000 * float(q[k, 4]):.1f} mm | margins: tilt {p[0]:.1f} deg, q2 {p[1]:.1f}, q3 {p[2]:.1f}, "
            f"q4 {p[3]:.1f}, |q34| {p[4]:.1f} deg, q5 {p[5]:.1f} mm"
        )
    return "\n".join(rows)


def search(reading: Reading, ex: dict, theta_bars, q3s, X0s, Z0s, pmys, verbose=True):
    keys = ("example_1", "example_3")
    data = {k: example_arrays(ex, k, reading.R_hm) for k in keys}
    best = None
    for tb in theta_bars:
        for q3 in q3s:
            hand = hand_for(reading, 0.0, 0.0, tb, q3)
            per = {}
            for k in keys:
                pm = np.array(reading.p_m_xz_mm[k]) / 1000.0
                per[k] = np.asarray(_grid(hand, jnp.asarray(data[k][0]), jnp.asarray(data[k][1]), jnp.asarray(pm),
                                          jnp.asarray(X0s), jnp.asarray(Z0s), jnp.asarray(pmys)))  # fmt: skip
            both = np.minimum(per[keys[0]].max(-1), per[keys[1]].max(-1))
            ix = np.unravel_index(np.argmax(both), both.shape)
            res = dict(theta_bar=tb, q3=q3, margin=float(both[ix]), X0=float(X0s[ix[0]]), Z0=float(Z0s[ix[1]]),
                       alone={k: float(per[k].max()) for k in keys},
                       alone_at={k: tuple(round(1000 * float(v[j]), 1) for v, j in
                                          zip((X0s, Z0s), np.unravel_index(np.argmax(per[k].max(-1)), both.shape)))
                                 for k in keys},
                       pmy={k: float(pmys[np.argmax(per[k][ix[0], ix[1]])]) for k in keys})  # fmt: skip
            if verbose:
                print(
                    f"  theta_bar {tb:4.1f} deg, q3 +-{q3:5.1f} deg: joint margin {res['margin']:7.1f} at "
                    f"X0 = {1000 * res['X0']:6.1f}, Z0 = {1000 * res['Z0']:6.1f} mm  "
                    f"(each alone: Ex1 {res['alone']['example_1']:.1f} at {res['alone_at']['example_1']}, "
                    f"Ex3 {res['alone']['example_3']:.1f} at {res['alone_at']['example_3']})",
                    flush=True,
                )
            if best is None or res["margin"] > best["margin"]:
                best = res
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=Path, default=None)
    ap.add_argument("--final-only", action="store_true", help="only step 3 (the chosen values)")
    ap.add_argument(
        "--xi0", action="store_true", help="screen xi at Example 3's initial pose over all reaching layouts"
    )
    args = ap.parse_args()
    ex = json.loads((args.examples or default_examples()).read_text())
    if args.xi0:
        xi0_screen(ex)
        return
    h = paper_hand()
    L1, L2 = float(h.l1), float(h.l2_min)
    t0 = time.time()

    X0s = np.arange(-0.06, 0.0601, 0.002)
    Z0s = np.arange(-0.20, 0.0001, 0.002)
    pmys = np.arange(0.26, 0.40, 0.002)
    ours = Reading("ours", *R_OURS, dx23=-L2, dz1=+L1, R_hm=EXAMPLE_R_HM,
                   p_m_xz_mm={"example_1": (5, 35), "example_3": (10, 63)})  # fmt: skip

    if not args.final_only:
        coarse(ex, ours, h, X0s, Z0s, pmys)
    final(ex, ours, theta_bar=THETA_BAR_DEG, q3=Q3_DEG, X0=X0_CHOSEN, Z0=Z0_CHOSEN)
    print(f"\n(total {time.time() - t0:.0f} s)")


def coarse(ex, ours, h, X0s, Z0s, pmys):
    L1, L2 = float(h.l1), float(h.l2_min)
    print("1) Alternative readings, theta_bar 20..60 deg, q3 +-180 deg (wide grid):")
    wide = dict(theta_bars=(20, 40, 60), q3s=(180,), X0s=np.arange(-0.2, 0.2001, 0.005),
                Z0s=np.arange(-0.3, 0.3001, 0.005), pmys=np.arange(0.22, 0.42, 0.005))  # fmt: skip
    alts = [
        Reading("brief: fingers 3/2 at -X_h, L2 = L2max - q1, printed mapping (Z_m, Y_m, X_m)", *R_BRIEF,
                dx23=-float(h.l2_max), dz1=-L1, R_hm=R_HM_PAPER,
                p_m_xz_mm={"example_1": (5, -35), "example_3": (10, 63)}),
        Reading("ours, Example 1 p_m,xz as printed (5, -35)", *R_OURS, dx23=-L2, dz1=+L1, R_hm=EXAMPLE_R_HM,
                p_m_xz_mm={"example_1": (5, -35), "example_3": (10, 63)}),
    ]  # fmt: skip
    for r in alts:
        print(f" {r.name}:")
        search(r, ex, **wide)

    print("\n2) Our reading (Example 1 p_m,xz = (5, +35) mm, Example 3 (10, 63) mm):")
    best = search(ours, ex, theta_bars=(25, 30, 34, 36, 38, 40, 45), q3s=(90, 105, 120, 150, 180),
                  X0s=X0s, Z0s=Z0s, pmys=pmys)  # fmt: skip
    print(f"\n   best: {best}")


def final(ex, ours, theta_bar, q3, X0, Z0):
    print(f"\n3) The chosen values: theta_bar {theta_bar} deg, q3 +-{q3} deg; fine grid around the optimum:")
    fine = search(ours, ex, theta_bars=(theta_bar,), q3s=(q3,), X0s=np.arange(X0 - 0.006, X0 + 0.0061, 0.0005),
                  Z0s=np.arange(Z0 - 0.006, Z0 + 0.0061, 0.0005), pmys=np.arange(0.30, 0.38, 0.0005), verbose=False)  # fmt: skip
    print(f"   optimum: margin {fine['margin']:.2f} at X0 = {1000 * fine['X0']:.1f}, Z0 = {1000 * fine['Z0']:.1f} mm")
    print(f"   at the rounded choice X0 = {1000 * X0:.0f} mm, Z0 = {1000 * Z0:.0f} mm:")
    at = search(ours, ex, theta_bars=(theta_bar,), q3s=(q3,), X0s=np.array([X0]), Z0s=np.array([Z0]),
                pmys=np.arange(0.30, 0.38, 0.0005), verbose=False)  # fmt: skip
    print(f"   margin {at['margin']:.2f}; p_m,y = {at['pmy']} m (each example's best)")
    hand = hand_for(ours, X0, Z0, theta_bar, q3)
    for k in ("example_1", "example_3"):
        c_h, n_h = example_arrays(ex, k, ours.R_hm)
        pm = np.array([ours.p_m_xz_mm[k][0] / 1000, at["pmy"][k], ours.p_m_xz_mm[k][1] / 1000])
        print(f"  {k}: p_m = {np.round(1000 * pm, 1)} mm")
        print(report_grasp(hand, c_h, n_h, pm))
    # Diagnostic: Example 3's optimized object position (-2.8, 76) mm keeps contacts C, D (fingers
    # 2, 3 have no q1); the paper moved A, B, so only C, D can be checked there.
    c_h, n_h = example_arrays(ex, "example_3", ours.R_hm)
    for pmy in (at["pmy"]["example_3"],):
        pm = np.array([-0.0028, pmy, 0.076])
        print(f"  example_3 optimized p_m = {np.round(1000 * pm, 1)} mm, contacts C, D only (A, B moved in the paper):")
        print("\n".join(report_grasp(hand, c_h, n_h, pm).splitlines()[2:]))


def xi0_screen(ex) -> None:
    """ξ at Example 3's initial configuration (q_s = 0, p_m,xz = (10, 63) mm, printed contacts)
    for every grid layout (X0, Z0, p_m,y) whose IK reaches all four contacts, geared limits."""
    from pipeline.examples import G_MS2, evaluate_configuration

    h = paper_hand()
    L1, L2 = float(h.l1), float(h.l2_min)
    ours = Reading("ours", *R_OURS, dx23=-L2, dz1=+L1, R_hm=EXAMPLE_R_HM, p_m_xz_mm={"example_3": (10, 63)})
    e3 = ex["example_3"]
    mg = e3["derived_not_printed"]["mass_kg"] * G_MS2 * np.array([0.0, 1.0, 0.0])
    mu = ex["hand_sec_2_1"]["friction_mu_urethane_mirror"]
    c_h, n_h = example_arrays(ex, "example_3", ours.R_hm)
    pm_xz = np.array([0.010, 0.063])
    X0s, Z0s, pmys = np.arange(-0.06, 0.0601, 0.002), np.arange(-0.14, 0.0201, 0.002), np.arange(0.30, 0.4001, 0.005)
    print("xi at Example 3's initial configuration over every layout that reaches A-D (geared limits):")
    for tb in (40, 60, 75):
        m3 = np.asarray(_grid(hand_for(ours, 0.0, 0.0, tb, Q3_DEG), jnp.asarray(c_h), jnp.asarray(n_h), jnp.asarray(pm_xz),
                              jnp.asarray(X0s), jnp.asarray(Z0s), jnp.asarray(pmys)))  # fmt: skip
        xs = []
        for a, b, c in np.argwhere(m3 > 0):
            p = np.array([pm_xz[0], pmys[c], pm_xz[1]])
            r = evaluate_configuration(hand_for(ours, X0s[a], Z0s[b], tb, Q3_DEG), p + c_h, n_h, np.zeros(2), p, mg, mu)
            xs.append(r["xi_N"])
        xs = np.array(xs)
        span = f"xi_0 min {xs.min():.2f}, median {np.median(xs):.2f}, max {xs.max():.2f} N" if len(xs) else "none"
        print(f"  theta_bar {tb} deg: {len(xs)} reaching layouts of {m3.size:,}; {span} (paper: 7.1 N)", flush=True)


if __name__ == "__main__":
    main()
