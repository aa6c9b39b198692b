"""Collision-free grasps (issue 18): the hand's capsules, the JAX clearance, the stored grasps.

References are independent of the code under test: trimesh's signed distance (not the
Open3D grid), the capsules rebuilt from ``finger_links`` with numpy, the floor from the
stable pose's rotation and the mesh's vertices.
"""

from __future__ import annotations

import copy
import importlib.resources

import numpy as np
import pytest
import trimesh
import yaml

import jaxgrasp as jg
from jaxgrasp import collision as CL
from jaxgrasp.hand import hand_from_dict
from pipeline import clearance as CLR

HAND = jg.paper_hand()


def _sleeve():
    from pipeline.samples import sample_meshes

    m = sample_meshes()["flanged-sleeve"]
    m.apply_scale(1e-3)
    m.apply_translation(-m.center_mass)
    return m


def _geometry(m, n=2000):
    pts, face = trimesh.sample.sample_surface(m, n, seed=0)
    return {"kind": "mesh", "vertices": m.vertices, "faces": m.faces, "points": pts, "normals": -m.face_normals[face]}


@pytest.fixture(scope="module")
def sleeve():
    m = _sleeve()
    R_wm = np.eye(3)
    floor = CLR.mesh_floor(R_wm, m.vertices)
    return m, floor, CLR.part_scene(_geometry(m), floor)


def _random_joints(i, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(HAND.q_lower)[i], np.asarray(HAND.q_upper)[i]
    return rng.uniform(lo, hi, (n, 5))


# --------------------------------------------------------------------------- geometry


def test_capsules_are_the_finger_links():
    for i in range(4):
        q = _random_joints(i, 7, i)
        L = np.asarray(jg.finger_links(HAND, i, q))
        assert L.shape == (7, 6, 3)
        # pad last: the FK of eq. (1); the inspection chain is the same function
        np.testing.assert_allclose(L[:, -1], np.asarray(jg.kinematics.finger_fk_hand(HAND, i, q)), atol=1e-12)
        from pipeline.inspection import finger_links as insp

        np.testing.assert_allclose(insp(HAND, i, q[0]), L[0], atol=1e-12)
        a, b, r = (np.asarray(x) for x in jg.finger_capsules(HAND, i, q))
        np.testing.assert_allclose(a, L[:, 1:5])
        np.testing.assert_allclose(b, L[:, 2:6])
        np.testing.assert_allclose(r, np.asarray(HAND.link_radius)[i])
        # segment lengths from the link parameters (independent of the chain code)
        lengths = np.linalg.norm(b - a, axis=-1)
        np.testing.assert_allclose(lengths[:, 0], abs(float(HAND.z12[i])), atol=1e-12)
        np.testing.assert_allclose(lengths[:, 1], np.hypot(float(HAND.x34[i]), float(HAND.y34[i])), atol=1e-12)
        np.testing.assert_allclose(lengths[:, 2], float(HAND.x45[i]) + q[:, 4], atol=1e-12)
        np.testing.assert_allclose(lengths[:, 3], np.hypot(float(HAND.y45[i]), float(HAND.z45[i])), atol=1e-12)


def test_sdf_grid_agrees_with_trimesh(sleeve):
    m, _, scene = sleeve
    rng = np.random.default_rng(3)
    q = rng.uniform(m.bounds[0] - 0.025, m.bounds[1] + 0.025, (3000, 3))
    ref = -trimesh.proximity.signed_distance(m, q)  # trimesh: > 0 inside
    got = np.asarray(CL.sdf_lookup(scene, q))
    err = got - ref
    assert np.abs(err).max() < 1.5e-3  # at edges within a cell of the surface, and the medial axis inside
    far = ref > 0.005  # outside, where clearances are decided (radius + margin >= 8 mm)
    # trilinear on a distance field: above the true value (the unsafe side) by ~h²/8d at convex
    # edges only; below it (safe) across the ridges over concave edges
    assert err[far].max() < 2e-4 and err[far].min() > -8e-4
    assert (np.sign(got) == np.sign(ref))[np.abs(ref) > 2e-3].all()
    # outside the grid: at least the distance to it, so never a false collision
    out = np.asarray(CL.sdf_lookup(scene, np.array([[0.5, 0.0, 0.0]])))
    assert out[0] > 0.4


def _box_sd(x, centre, half):  # the exact signed distance to an axis-aligned box, > 0 outside
    d = np.abs(x - centre) - half
    return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(axis=-1), 0.0)


def test_sdf_of_an_assembly_of_overlapping_bodies_is_their_union():
    """A mesh of three closed boxes that overlap and share faces, concatenated (how an
    assembly comes out of CAD): one ray parity over every face signs the overlaps outside;
    the field is the union's, measured against the analytic union (min of the boxes' exact
    signed distances): exact outside, inside never deeper than the union, and 1-Lipschitz."""
    boxes = [
        ((0.0, 0.0, 0.0), (0.03, 0.02, 0.01)),
        ((0.02, 0.0, 0.0), (0.03, 0.02, 0.01)),  # overlapping
        ((0.0, 0.0, 0.02), (0.03, 0.02, 0.01)),
    ]  # fmt: skip  (shares the face z = 0.01)
    parts = [trimesh.creation.box(2 * np.array(h), trimesh.transformations.translation_matrix(c)) for c, h in boxes]
    m = trimesh.util.concatenate(parts)
    assert len(m.split(only_watertight=False)) == 3
    rng = np.random.default_rng(5)
    q = rng.uniform(m.bounds[0] - 0.02, m.bounds[1] + 0.02, (4000, 3))
    ref = np.min([_box_sd(q, np.array(c), np.array(h)) for c, h in boxes], axis=0)
    got = CLR.mesh_sdf(m.vertices, m.faces, q)
    out = ref > 1e-4
    np.testing.assert_allclose(got[out], ref[out], atol=2e-7)  # float32 in Open3D
    assert (got[ref < -1e-4] < 0).all()  # the overlaps (inside two boxes) are inside
    assert (got[ref < 0] >= ref[ref < 0] - 2e-7).all()  # an internal face: shallower, never deeper
    # the grid's measured constant: 2 for this field, larger for one with a sign error
    scene = CLR.part_scene({"kind": "mesh", "vertices": m.vertices, "faces": m.faces,
                            "points": m.vertices, "normals": -m.vertex_normals})  # fmt: skip
    assert float(scene.lipschitz) == pytest.approx(2.0, abs=1e-5)
    g = np.add.outer(np.add.outer(np.arange(8.0), np.arange(8.0)), np.arange(8.0)) * 0.001  # slope 1
    assert CL.sdf_lipschitz(g, 0.001) == pytest.approx(2.0, abs=1e-5)
    g[4, 4, 4] = -g[4, 4, 4]  # a sign error: an edge of slope 2·0.012/0.001 + 1 = 25
    assert CL.sdf_lipschitz(g, 0.001) == pytest.approx(np.sqrt(3 * 25.0**2 + 1), rel=1e-5)


def test_jax_clearance_against_numpy_reference(sleeve):
    m, floor, scene = sleeve
    R = np.eye(3)
    for i in range(4):
        q = _random_joints(i, 40, 10 + i)
        # the part placed where finger i's pad is: clearances around zero, both signs
        L = np.asarray(jg.finger_links(HAND, i, q))
        rng = np.random.default_rng(i)
        p = L[:, 5] + rng.normal(0.0, 0.02, (len(q), 3))
        part, fl = CL.finger_clearance(HAND, i, q, R, p, scene)
        ref_part, ref_floor = [], []
        for k in range(len(q)):
            x, seg = [], []
            for s, n in enumerate(CL.SAMPLES):
                a_, b_ = L[k, s + 1], L[k, s + 2]
                # the pad holder from the end of link 5 up to the pad patch around the contact
                end = 1.0 - float(HAND.pad_patch[i]) / np.linalg.norm(b_ - a_) if s == 3 else 1.0
                t = np.linspace(0, end, n)[:, None]
                x.append(a_ + t * (b_ - a_))
                seg.append(np.full(n, s))
            x, seg = np.concatenate(x), np.concatenate(seg)
            r = np.asarray(HAND.link_radius)[i][seg]
            xm = x - p[k]
            keep = np.linalg.norm(x - L[k, 5], axis=1) > float(HAND.pad_patch[i]) - 1e-9
            sd = -trimesh.proximity.signed_distance(m, xm)
            ref_part.append(np.min(np.where(keep, sd - r, np.inf)))
            ref_floor.append(np.min(xm @ floor[0] - floor[1] - r))
        np.testing.assert_allclose(fl, ref_floor, atol=1e-9)
        ref_part = np.array(ref_part)
        assert np.abs(part - ref_part).max() < 1.5e-3
        assert (np.sign(part) == np.sign(ref_part))[np.abs(ref_part) > 2e-3].all()


def test_branch_clearance_masks_and_body(sleeve):
    _, _, scene = sleeve
    q = np.stack([_random_joints(i, 12, 20 + i) for i in range(4)], axis=1)[:, :, None, :].repeat(2, axis=2)
    R = np.broadcast_to(np.eye(3), (12, 3, 3))
    p = np.tile([0.0, 0.30, 0.04], (12, 1))
    valid = np.ones((12, 4, 2), bool)
    valid[0, 1, :] = False  # finger 1 unreachable in configuration 0
    valid[1, 2, 1] = False
    out = CL.branch_clearance(HAND, q, R, p, scene, valid=valid)
    assert np.isinf(out["part"][0, 1]).all() and np.isinf(out["body_part"][0])
    assert np.isinf(out["part"][1, 2, 1]) and np.isfinite(out["part"][1, 2, 0])
    for i in range(4):
        ref, _ = CL.finger_clearance(HAND, i, q[2:, i, 0], R[2:], p[2:], scene)
        np.testing.assert_allclose(out["part"][2:, i, 0], ref)
    # palm and bases: the part's samples against the boxes (numpy), where the bound is small
    P_h = np.asarray(scene.points) + p[2]
    palm = np.asarray(HAND.palm)
    d = np.abs(P_h - palm[0]) - palm[1]
    ref_palm = np.min(np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0))
    assert out["body_part"][2] <= ref_palm + 1e-12


def test_body_bound_on_the_host_is_the_traced_one(sleeve):
    """The palm's and bases' bound in numpy (what the synthesis calls) against the traced
    single-configuration reference, vmapped: random carriages, orientations, positions and
    floors."""
    import jax
    from scipy.spatial.transform import Rotation

    _, _, scene = sleeve
    rng = np.random.default_rng(7)
    C = 50
    q1s = rng.uniform(0.0, 0.03, (C, 4))
    R = Rotation.random(C, random_state=8).as_matrix()
    p = rng.normal([0.0, 0.25, 0.05], 0.1, (C, 3))
    up = rng.normal(size=3)
    sc = CLR.with_floor(scene, (up / np.linalg.norm(up), -0.04))
    ref = jax.vmap(CL._body_bound, in_axes=(None, 0, 0, 0, None))(HAND, q1s, R, p, sc)
    got = CL._body_bound_np(HAND, q1s, R, p, sc)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, np.asarray(r), rtol=0, atol=1e-12)
    assert (got[0] < 0).any() and (got[0] > 0).any() and (got[1] < 0).any() and (got[1] > 0).any()


def _sleeve_sets(m, n: int):
    """The sleeve as an object, its orientation in Σ_h, n drawn contact sets and their
    contacts, normals and p_m at the working point."""
    from pipeline import candidates as C

    pts, face = trimesh.sample.sample_surface(m, 3000, seed=1)
    obj = jg.ObjectModel(pts, -m.face_normals[face], 0.5, 1.0, name="sleeve")
    R = C.R_HW @ np.eye(3)
    cand = C.sample_candidates(obj.points, obj.normals, R, 2000, 0)[:n]
    ch, nh, p_m = C._place(HAND, obj, R, cand)
    return obj, R, cand, ch, nh, p_m


def test_candidate_screen_matches_a_loop_over_candidates(sleeve):
    """The bucketed screen (all fingers' IK in one padded batch) against one candidate at a
    time: the same reachable and collision-free sets, over more than one bucket."""
    from jaxgrasp.kinematics import finger_ik_hand
    from pipeline import candidates as C

    m, floor, scene = sleeve
    obj, R, cand, ch, nh, p_m = _sleeve_sets(m, 100)
    coll = CL.Collision(scene, 0.003)
    reach, clear, free = C.screen(HAND, ch, nh, R, p_m, coll)
    ref_reach, ref_clear, ref_free = [], [], []
    for c in range(len(cand)):
        sols = [finger_ik_hand(HAND, i, ch[c, i], nh[c, i]) for i in range(4)]
        q = np.stack([np.asarray(s.q) for s in sols])[None]  # (1, 4, B, 5)
        valid = np.stack([np.asarray(s.valid) for s in sols])[None]
        ok = bool(valid.any(axis=2).all())
        ref_reach.append(ok)
        cl = CL.branch_clearance(HAND, q, R, p_m[c : c + 1], scene, valid) if ok else None
        ref_clear.append(ok and bool((valid & CL.clear_mask(cl, 0.003)).any(axis=2).all()))
        ref_free.append(valid[0] & CL.clear_mask(cl, 0.003)[0] if ref_clear[-1] else np.zeros_like(valid[0]))
    assert len(cand) > 64 and 0 < clear.sum() < reach.sum()  # two buckets, both outcomes
    np.testing.assert_array_equal(reach, ref_reach)
    np.testing.assert_array_equal(clear, ref_clear)
    # The early-exit mask: per branch, the full check's for every clear set (the LP batch
    # takes it instead of checking again), all False for the others.
    np.testing.assert_array_equal(free, np.stack(ref_free))
    c = np.flatnonzero(clear)
    mg = obj.mass_kg * jg.synthesis.G_MS2 * jg.synthesis.GRAVITY_H
    args = (HAND, ch[c], nh[c], np.zeros((len(c), 2)), p_m[c], mg, obj.mu)
    passed = jg.synthesis.evaluate(*args, free=free[c])
    checked = jg.synthesis.evaluate(*args, collision=coll, R_hm=R)
    # A few sets: checked inside their finger_constraints program (compiled without YNN
    # fusions), whose polyhedra round differently from the batch's at 1e-15.
    np.testing.assert_allclose(passed.margin, checked.margin, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(passed.branches, checked.branches)


def test_small_batches_narrowed_in_one_program_match_the_host_narrowing(sleeve):
    """The synthesis narrows batches of up to FUSED_MAX configurations inside their
    finger_constraints program: the same IK mask as the finger_constraints batch followed by
    the host narrowing, on sets that reach and do not, whose fingers collide and do not, with
    the part behind the palm (the palm and bases decide) and with a floor above the hand."""
    S = jg.synthesis
    m, floor, scene = sleeve
    obj, R, cand, ch, nh, p_m = _sleeve_sets(m, 48)
    qs = np.zeros((len(cand), 2))
    reach = np.asarray(S._constraints(HAND, ch, nh, qs, obj.mu, 8, "hull").valid).any(axis=2).all(axis=1)
    r = np.flatnonzero(reach)  # the part behind the palm, away from the fingers: through it, then clear of it
    behind = [np.broadcast_to(np.asarray(HAND.palm)[0] - [0.0, dy, 0.0], (len(r), 3)) for dy in (0.06, 0.1)]
    noisy = p_m + np.random.default_rng(3).normal(0.0, 0.01, p_m.shape)  # some sets reach, some do not
    everything = np.arange(len(cand))
    seen = {"finger removes": 0, "body decides": 0, "unreachable": 0, "kept": 0}
    cases = [(floor, everything, noisy), ((floor[0], floor[1] + 0.5), everything, noisy)]
    cases += [(None, r, w) for w in behind]  # no floor: the part is off its pose
    assert 0 < len(r) < len(cand)
    for fl, rows, where in cases:
        coll = CL.Collision(CLR.with_floor(scene, fl), 0.003)
        for lo in range(0, len(rows), S.FUSED_MAX):
            sl, at = rows[lo : lo + S.FUSED_MAX], where[lo : lo + S.FUSED_MAX]
            plain = S._constraints(HAND, ch[sl], nh[sl], qs[sl], obj.mu, 8, "hull")
            ref = S._collision_free(HAND, plain, R, at, coll)
            got = S._constraints_clear(HAND, ch[sl], nh[sl], qs[sl], obj.mu, 8, "hull", R, at, coll)
            np.testing.assert_array_equal(got.valid, ref.valid)
            for field in ("q", "JT", "A", "b"):
                np.testing.assert_allclose(getattr(got, field), getattr(plain, field), rtol=0, atol=1e-12)
            cl = CL.branch_clearance(HAND, plain.q, R, at, coll.scene, valid=plain.valid)
            v = np.asarray(plain.valid)
            fingers_ok = v & (cl["part"] >= 0.003) & (cl["floor"] >= 0.003)
            live = v.any(axis=2).all(axis=1)
            seen["unreachable"] += int((~live).sum())
            seen["finger removes"] += int((v & ~fingers_ok).sum())
            kept = np.asarray(ref.valid).any(axis=(1, 2))
            seen["body decides"] += int((live & fingers_ok.any(axis=(1, 2)) & ~kept).sum())
            seen["kept"] += int(np.asarray(ref.valid).sum())
    assert min(seen.values()) > 0, seen


def _plate_upright():
    """An 8 mm steel plate (80 x 110 mm) standing on its 80 mm edge, faces along Z_h: pinched
    across its faces, both sides' fingers must reach within 4 mm of the mid-plane."""
    m = trimesh.creation.box((0.08, 0.11, 0.008))  # Σ_m: x along X_h, y up, z across the faces
    m.apply_translation(-m.center_mass)
    return m


def test_placements_reach_sets_the_working_point_alone_does_not():
    """A candidate takes the first of the hand's placements that passes the screen: the
    same placement as trying every candidate at every placement one by one (the reference
    loop), and a thin plate pinched across its faces, which the working point alone does not
    reach with every finger, is reached on the mid-plane."""
    from jaxgrasp.kinematics import working_point
    from pipeline import candidates as C

    m = _plate_upright()
    pts, face = trimesh.sample.sample_surface(m, 3000, seed=2)
    obj = jg.ObjectModel(pts, -m.face_normals[face], 0.5, 1.0, name="plate")
    R_wm = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Σ_m's y up in the world
    R = C.R_HW @ R_wm
    floor = CLR.mesh_floor(R_wm, m.vertices)
    coll = CL.Collision(CLR.part_scene(_geometry(m), floor), 0.003)
    cand = C.sample_candidates(obj.points, obj.normals, R, 2000, 0)[:120]
    assert np.ptp((obj.points[cand] @ R.T)[:, :, 2], axis=1).max() < 0.009  # every set pinches the 8 mm faces
    where, reach, _ = C.place_candidates(HAND, obj, R, cand, coll)
    P = C.placements(HAND)
    ref_where, ref_reach = np.full(len(cand), -1), np.zeros(len(cand), bool)
    for c in range(len(cand)):
        for k, centre in enumerate(P):
            ch, nh, p_m = C._place(HAND, obj, R, cand[c : c + 1], centre)
            r, ok, _ = C.screen(HAND, ch, nh, R, p_m, coll)
            ref_reach[c] |= r[0]
            if ok[0] and ref_where[c] < 0:
                ref_where[c] = k
    np.testing.assert_array_equal(where, ref_where)
    np.testing.assert_array_equal(reach, ref_reach)
    wp = len(P) - 1  # the working point is the last placement
    np.testing.assert_allclose(P[wp], working_point(HAND))
    ch, nh, p_m = C._place(HAND, obj, R, cand)
    assert not C.screen(HAND, ch, nh, R, p_m, coll)[1].any()  # the working point alone: no set
    assert (where >= 0).sum() >= 20 and (where != wp).all()  # the mid-plane placements: many


def test_sampled_sets_are_the_prefilter_written_out(sleeve):
    """sample_candidates filters the spread along Y_h on the survivors of the X tests only,
    with the four columns' max and min: the same sets as every test on every drawn set with
    numpy's ptp (the reference, the same random stream)."""
    from pipeline import candidates as C

    m, _, _ = sleeve
    pts, face = trimesh.sample.sample_surface(m, 3000, seed=3)
    N = -m.face_normals[face]
    turned = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]) @ C.R_HW  # 90 deg about Y_h
    for R, seed in ((C.R_HW, 0), (C.R_HW, 5), (turned, 2)):
        rng = np.random.default_rng(seed)
        P, Nh = pts @ R.T, N @ R.T
        pool = [np.flatnonzero(Nh @ C.PUSH[i] >= 0.5) for i in range(4)]
        out, n = [], 300
        while sum(len(o) for o in out) < n and len(out) < 20:
            idx = np.stack([rng.choice(pool[i], 4 * n) for i in range(4)], axis=1)
            X, Y = P[idx, 0], P[idx, 1]
            dx = 0.5 * (X[:, 0] + X[:, 1]) - 0.5 * (X[:, 3] + X[:, 2])
            ok = (np.abs(X[:, 0] - X[:, 1]) < 0.03) & (np.abs(X[:, 3] - X[:, 2]) < 0.03)
            ok &= (dx > 0.03) & (dx < 0.16) & (np.ptp(Y, axis=1) < 0.03)
            out.append(idx[ok])
        ref = np.unique(np.concatenate(out), axis=0)[:n]
        got = C.sample_candidates(pts, N, R, n, seed)
        assert len(got) > 0
        np.testing.assert_array_equal(got, ref)


def test_draws_screened_together_are_the_draws_one_after_another(sleeve):
    """With the collision check, the draws after the first are screened as one batch: the
    same sets, placements, free branches and count as the reference loop that screens one
    draw after another (each without the sets drawn before it) and stops once the first
    draw's reachable count is filled."""
    from pipeline import candidates as C

    m, floor, scene = sleeve
    pts, face = trimesh.sample.sample_surface(m, 3000, seed=3)
    obj = jg.ObjectModel(pts, -m.face_normals[face], 0.5, 1.0, name="sleeve")
    R = C.R_HW
    n = 150
    for margin in (0.003, 0.012):  # the larger margin leaves no set: the draws give up
        coll = CL.Collision(scene, margin)
        P = C.placements(HAND)
        keep, seen, target, drawn, draws = [], set(), None, 0, 0
        for d in range(C.MAX_DRAWS):
            cand = C.sample_candidates(obj.points, obj.normals, R, n, 7 + d)
            cand = np.array([c for c in cand if tuple(c) not in seen], int).reshape(-1, 4)
            if not len(cand):
                break
            seen.update(map(tuple, cand))
            drawn, draws = drawn + len(cand), draws + 1
            where, reach, free = C.place_candidates(HAND, obj, R, cand, coll, P)
            target = max(1, int(reach.sum())) if target is None else target
            keep.append((cand[where >= 0], P[where[where >= 0]], free[where >= 0]))
            got = sum(len(k[0]) for k in keep)
            if got >= target or (got == 0 and d + 1 >= C.GIVE_UP_DRAWS):
                break
        sets, centre, free, n_drawn = C._screened_candidates(HAND, obj, R, n, 7, coll, None)
        np.testing.assert_array_equal(sets, np.concatenate([k[0] for k in keep])[:target])
        np.testing.assert_array_equal(centre, np.concatenate([k[1] for k in keep])[:target])
        np.testing.assert_array_equal(free, np.concatenate([k[2] for k in keep])[:target])
        assert n_drawn == drawn
        assert draws > 2  # the batch of later draws was exercised (4 draws; 3 and none found)


@pytest.mark.parametrize(
    "finger, height, hits", [(0, 0.09, "part"), (1, 0.115, "part"), (2, 0.004, "floor"), (3, 0.03, "")]
)
def test_raster_bound_matches_the_exact_cell_check(sleeve, finger, height, hits):
    """The reachable-area raster with the Lipschitz bound (collision.raster_valid) is the
    exact per-(cell, branch) check, cell for cell, and the bound decides most pairs."""
    from functools import partial

    from jaxgrasp import reach
    from jaxgrasp.kinematics import finger_fk_hand
    from pipeline.candidates import PUSH, R_HW

    m, floor, scene = sleeve
    geo = _geometry(m, 3000)
    N = geo["normals"] @ R_HW.T  # Σ_m -> Σ_h orientation (R_wm = I)
    h = geo["points"] @ floor[0] - floor[1]  # height above the floor
    # a contact facing the finger's push direction at about the given height
    j = int(np.argmin(np.where(N @ PUSH[finger] > 0.9, np.abs(h - height), np.inf)))
    coll = CL.Collision(scene, 0.003)
    pad = np.asarray(finger_fk_hand(HAND, finger, np.asarray(HAND.q_nominal)[finger]))

    def naive(cells_h, q):
        part, fl = CL.finger_clearance(HAND, finger, q, R_HW, cells_h - R_HW @ geo["points"][j], scene)
        return (part >= coll.margin) & (fl >= coll.margin)

    stats: dict = {}
    fast = partial(CL.raster_valid, HAND, finger, R_hm=R_HW, c_m=geo["points"][j], collision=coll, stats=stats)
    a_ref = reach.finger_area(HAND, finger, pad, N[j], cell_clear=naive)
    a_new = reach.finger_area(HAND, finger, pad, N[j], raster=fast)
    a_ik = reach.finger_area(HAND, finger, pad, N[j])
    v_ref, v_new, v_ik = a_ref.grid[2], a_new.grid[2], a_ik.grid[2]
    np.testing.assert_array_equal(v_new, v_ref)
    np.testing.assert_array_equal(a_new.boxes, a_ref.boxes)
    assert not (v_ref & ~v_ik).any()
    assert (v_ik & ~v_ref).any() == bool(hits)  # cells that only a collision makes invalid
    if hits == "floor":  # a contact 4 mm above the floor: the link ends hit it everywhere
        assert v_ref.sum() == 0 and stats["floor"] == stats["pairs"]
    else:
        assert v_ref.sum() > 0 and stats["bounded"] > 0.6 * stats["pairs"]


def test_rasters_checked_together_match_each_raster_alone(sleeve):
    """collision.rasters_valid (the synthesis's rasters of all starts in one batch per stage)
    gives each raster the mask of its exact per-(cell, branch) check, whatever it is batched
    with: four fingers, contacts at four heights (part, floor and free cases), one call."""
    from jaxgrasp import reach
    from jaxgrasp.kinematics import finger_fk_hand
    from pipeline.candidates import PUSH, R_HW

    m, floor, scene = sleeve
    geo = _geometry(m, 3000)
    N = geo["normals"] @ R_HW.T
    h = geo["points"] @ floor[0] - floor[1]
    coll = CL.Collision(scene, 0.003)
    jobs, refs = [], []
    for finger, height in ((0, 0.09), (1, 0.115), (2, 0.004), (3, 0.03)):
        j = int(np.argmin(np.where(N @ PUSH[finger] > 0.9, np.abs(h - height), np.inf)))
        pad = np.asarray(finger_fk_hand(HAND, finger, np.asarray(HAND.q_nominal)[finger]))
        w = reach.raster_window(HAND, finger, pad, N[j])
        jobs.append(CL.RasterJob(finger, w.X, w.Z, w.y_h, w.n_h, R_HW, geo["points"][j]))

        def naive(cells_h, q, finger=finger, j=j):
            part, fl = CL.finger_clearance(HAND, finger, q, R_HW, cells_h - R_HW @ geo["points"][j], scene)
            return (part >= coll.margin) & (fl >= coll.margin)

        refs.append(reach.finger_area(HAND, finger, pad, N[j], cell_clear=naive).grid[2])
    stats: dict = {}
    together = CL.rasters_valid(HAND, jobs, coll, stats)
    assert len(together) == len(jobs)
    for job, v, ref in zip(jobs, together, refs):
        np.testing.assert_array_equal(v, ref)
        np.testing.assert_array_equal(CL.raster_valid(HAND, *job, collision=coll), ref)
    assert sum(v.any() for v in together) == 3 and stats["pairs"] > stats["bounded"] > 0


def test_raster_bound_holds_on_a_field_with_sign_errors(sleeve):
    """A field with sign errors (grid points outside the part signed inside, as one ray parity
    signed trimesh's ten-body box.STL, or a capture's nearest-sample sign) is steeper than a
    distance field: its measured constant keeps the raster bound the exact check's, where
    the constant of a true field (2) calls cells clear that the exact check rejects."""
    import jax

    from jaxgrasp import reach
    from jaxgrasp.kinematics import finger_fk_hand
    from pipeline.candidates import PUSH, R_HW

    m, floor, scene = sleeve
    geo = _geometry(m, 3000)
    vals = np.asarray(scene.values).copy()
    dims = np.asarray(scene.dims)
    g = vals[: int(np.prod(dims))]  # a view: the grid part of vals
    flip = (g > 0.006) & (g < 0.03) & (np.random.default_rng(0).random(len(g)) < 0.02)
    g[flip] = -g[flip]
    L = CL.sdf_lipschitz(g.reshape(dims), float(scene.spacing))
    assert L > 20.0
    N = geo["normals"] @ R_HW.T
    h = geo["points"] @ floor[0] - floor[1]
    false_clear = {}
    for L_used in (L, 2.0 * (1.0 + 1e-6)):
        bad = scene._replace(values=jax.device_put(vals), lipschitz=jax.device_put(np.float64(L_used)))
        coll = CL.Collision(bad, 0.003)
        jobs, refs = [], []
        for finger, height in ((0, 0.03), (3, 0.03), (1, 0.05)):
            j = int(np.argmin(np.where(N @ PUSH[finger] > 0.9, np.abs(h - height), np.inf)))
            pad = np.asarray(finger_fk_hand(HAND, finger, np.asarray(HAND.q_nominal)[finger]))

            def naive(cells_h, q, finger=finger, j=j, bad=bad):
                part, fl = CL.finger_clearance(HAND, finger, q, R_HW, cells_h - R_HW @ geo["points"][j], bad)
                return (part >= coll.margin) & (fl >= coll.margin)

            refs.append(reach.finger_area(HAND, finger, pad, N[j], cell_clear=naive).grid[2])
            w = reach.raster_window(HAND, finger, pad, N[j])
            jobs.append(CL.RasterJob(finger, w.X, w.Z, w.y_h, w.n_h, R_HW, geo["points"][j]))
        got = CL.rasters_valid(HAND, jobs, coll)
        assert all(r.sum() > 1000 for r in refs)
        false_clear[L_used] = sum(int((v & ~r).sum()) for v, r in zip(got, refs))
        if L_used == L:  # the measured constant: the exact check's masks
            for v, r in zip(got, refs):
                np.testing.assert_array_equal(v, r)
    assert false_clear[L] == 0 and false_clear[2.0 * (1.0 + 1e-6)] > 0  # the constant matters here


# --------------------------------------------------------------------------- bad hand files


@pytest.fixture()
def paper_yaml():
    res = importlib.resources.files("jaxgrasp").joinpath("data").joinpath("paper_hand.yaml")
    return yaml.safe_load(res.read_text(encoding="utf-8"))


@pytest.mark.parametrize(
    "finger, field, value, message",
    [
        (2, "link_radius", [0.012, -0.01, 0.008, 0.005], "fingers[2].link_radius: the radius of link 3"),
        (1, "link_radius", None, "fingers[1].link_radius: missing required field"),
        (3, "Z12", 0.0, "fingers[3].Z12: link 2 has zero length"),
        (0, "pad_radius", 0.0, "fingers[0].pad_radius: must be > 0"),
        (1, "base_box", [[0, 0, 0], [0.02, 0.0, 0.02]], "fingers[1].base_box: half sizes"),
    ],
)
def test_bad_hand_geometry_names_finger_and_field(paper_yaml, finger, field, value, message):
    d = copy.deepcopy(paper_yaml)
    if value is None:
        del d["fingers"][finger][field]
    else:
        d["fingers"][finger][field] = value
    with pytest.raises(ValueError) as exc:
        hand_from_dict(d, "hand.yaml")
    assert str(exc.value).startswith(f"hand.yaml: {message}")


def test_zero_length_pad_holder(paper_yaml):
    d = copy.deepcopy(paper_yaml)
    d["fingers"][0]["Y45"] = 0.0
    d["fingers"][0]["Z45"] = 0.0
    with pytest.raises(ValueError, match=r"fingers\[0\]\.Y45: the pad holder \(Y45, Z45\) has zero length"):
        hand_from_dict(d, "hand.yaml")
    d = copy.deepcopy(paper_yaml)
    del d["palm"]
    with pytest.raises(ValueError, match="hand.yaml: palm: missing required field"):
        hand_from_dict(d, "hand.yaml")


# --------------------------------------------------------------------------- Example 3


def test_example3_initial_on_the_mirror_point_set():
    """Example 3's initial grasp against the mirror point set (a free surface: signed by its
    normals, no floor): what the collision check changes there."""
    from pipeline.examples import (
        EXAMPLE_R_HM,
        example3_contacts_m,
        example_contacts_in_hand,
        example_p_m,
        mirror_point_set,
    )

    pts, nrm, _ = mirror_point_set()
    scene = CLR.part_scene(
        {"kind": "cloud", "vertices": pts, "faces": np.zeros((0, 3), int), "points": pts, "normals": nrm}
    )
    c_m, n_m = example3_contacts_m()
    p_m = example_p_m("example_3_initial")
    ch, nh = example_contacts_in_hand(c_m, n_m, p_m)
    q = np.zeros((1, 4, 4, 5))
    valid = np.zeros((1, 4, 4), bool)
    for i in range(4):
        sol = jg.finger_ik(
            HAND,
            i,
            jg.kinematics.point_hand_to_finger(HAND, i, ch[i]),
            jg.kinematics.dir_hand_to_finger(HAND, i, nh[i]),
        )
        q[0, i], valid[0, i] = np.asarray(sol.q), np.asarray(sol.valid)
    assert valid[0].any(axis=1).all()  # the printed contacts are reachable (kinematics unchanged)
    out = CL.branch_clearance(HAND, q, EXAMPLE_R_HM[None], p_m[None], scene, valid=valid)
    assert np.isfinite(out["floor"][valid]).all() and (out["floor"][valid] > 100.0).all()  # no floor
    free = CL.clear_mask(out, CLR.MARGIN_M) & valid
    # What the check changes there: fingers A-C (0-2) keep a branch clear by the 3 mm margin;
    # D (finger 3, the tightest pad tilt, 36.6 of 40 deg) stays outside the surface but its pad
    # holder comes within the margin, so a collision-checked Example 3 would need D moved (or a
    # margin under its clearance). The paper's Example 3 (forces, optimization) runs without the
    # check, as the paper's hand has no body: its figures are unchanged.
    assert free[0, :3].any(axis=1).all(), np.round(out["part"][0] * 1e3, 1)
    d = out["part"][0, 3][valid[0, 3]]
    assert not free[0, 3].any() and 0.0 < d.max() < CLR.MARGIN_M
    b3 = int(np.flatnonzero(valid[0, 3])[np.argmax(d)])
    rec = {"fingers": [{"joints": q[0, i, b3 if i == 3 else int(np.flatnonzero(valid[0, i])[0])].tolist()} for i in range(4)],
           "object_in_hand": {"rotation": EXAMPLE_R_HM.tolist(), "position_m": p_m.tolist()}}  # fmt: skip
    cc = CLR.capsule_clearances(HAND, rec, {"kind": "cloud", "vertices": pts, "faces": np.zeros((0, 3), int), "points": pts,
                                            "normals": nrm})  # fmt: skip
    assert int(np.argmin(cc[3])) == 3  # the pad holder binds


# --------------------------------------------------------------------------- stored grasps


@pytest.fixture(scope="module")
def sample_batch(tmp_path_factory):
    """Two sample parts (the flanged sleeve and the L-bracket: a flange and an inner corner)
    through precompute with the collision check, small options."""
    from pipeline.precompute import PrecomputeOptions, precompute
    from pipeline.samples import CATALOG, sample_meshes

    d = tmp_path_factory.mktemp("collide")
    for name in ("flanged-sleeve", "l-bracket"):
        (d / f"{name}.stl").write_bytes(sample_meshes()[name].export(file_type="stl"))
    lines = [
        ln for ln in CATALOG.splitlines() if ln.startswith(("hand", "parts")) or "flanged" in ln or "bracket" in ln
    ]
    (d / "catalog.yaml").write_text("\n".join(lines) + "\n")
    opt = PrecomputeOptions(max_poses=2, yaws=(0.0,), n_candidates=800)
    summary = precompute(d / "catalog.yaml", d / "g.db", opt, out=open(d / "log.txt", "w"))
    return d, summary, opt


def test_every_stored_grasp_passes_the_independent_check(sample_batch):
    from db.store import Store
    from pipeline.mesh import load_mesh_part

    d, summary, opt = sample_batch
    n = 0
    with Store(d / "g.db") as st:
        for p in st.parts():
            if p["grasps"] == 0:
                continue
            part = load_mesh_part(p["id"], d / f"{p['id']}.stl", 1e-3, 1.0)
            geo = st.geometry(p["id"])
            mesh = trimesh.Trimesh(geo["vertices"], geo["faces"])
            np.testing.assert_allclose(mesh.bounds, part.mesh.bounds, atol=1e-9)
            floors = {
                int(s["stable_pose"]): CLR.mesh_floor(s["rotation"], mesh.vertices) for s in st.stable_poses(p["id"])
            }
            recs = st.grasps(p["id"])
            for r, c in zip(recs, CLR.independent_check(HAND, recs, mesh, floors, margin=opt.clearance_margin_m)):
                assert c["ok"], (p["id"], r["stable_pose"], r["rank"], c)
                assert r["clearance_m"] >= opt.clearance_margin_m
                n += 1
    assert n > 0


def test_plan_skips_grasps_that_hit_the_scene(sample_batch):
    """Pick time: the planned hand against a scene cloud in the arm frame (one check), the
    next stored grasp taken while the hand would hit it."""
    from db.store import Store
    from service.plan import first_free, plan_grasp

    d, _, _ = sample_batch
    with Store(d / "g.db") as st:
        pid = next(p["id"] for p in st.parts() if p["grasps"] >= 2)
        k = st.grasps(pid)[0]["stable_pose"]
        gs = st.grasps(pid, stable_pose=k)
        geo = st.geometry(pid)
        R_wm = np.asarray(next(s["rotation"] for s in st.stable_poses(pid) if s["stable_pose"] == k))
    assert len(gs) >= 2
    n, h = CLR.mesh_floor(R_wm, geo["vertices"])
    p_am = np.array([0.5, 0.1, -h])  # resting on the floor z = 0 of the arm frame
    part_a = np.asarray(geo["points"]) @ R_wm.T + p_am
    xy = np.stack(np.meshgrid(np.linspace(0.2, 0.8, 40), np.linspace(-0.2, 0.4, 40)), -1).reshape(-1, 2)
    floor = np.c_[xy, np.zeros(len(xy))]
    scene = np.concatenate([floor, part_a])  # the part's own points are left out by the check
    g, plan, chk = first_free(HAND, gs, p_am, R_wm, scene, part_a)
    assert g["grasp_id"] == gs[0]["grasp_id"] and not chk["skipped"] and chk["clearance_m"] >= chk["margin_m"]
    # the part's own points are left out, with the floor right under it (within 4 mm of the part)
    assert 0.9 * len(floor) < chk["points"] < len(floor)
    # an obstacle on rank 1's finger 2 (its links 4-5, in the arm frame): rank 1 skipped
    hp = plan_grasp(gs[0], p_am, R_wm)["hand_pose"]
    L = np.asarray(jg.finger_links(HAND, 2, np.asarray(gs[0]["fingers"][2]["joints"])))
    obst = (0.5 * (L[3] + L[4])) @ np.asarray(hp["rotation"]).T + np.asarray(hp["position_m"])
    g2, _, chk2 = first_free(HAND, gs, p_am, R_wm, np.concatenate([scene, obst[None]]), part_a)
    assert chk2["skipped"][0]["grasp_id"] == gs[0]["grasp_id"] and chk2["skipped"][0]["clearance_m"] < 0
    if g2 is not None:
        assert g2["grasp_id"] != gs[0]["grasp_id"] and chk2["clearance_m"] >= chk2["margin_m"]
    # a scene point on every grasp's hand: none is free
    blocks = []
    for gg in gs:
        hp = plan_grasp(gg, p_am, R_wm)["hand_pose"]
        L = np.asarray(jg.finger_links(HAND, 0, np.asarray(gg["fingers"][0]["joints"])))
        blocks.append((0.5 * (L[3] + L[4])) @ np.asarray(hp["rotation"]).T + np.asarray(hp["position_m"]))
    g3, plan3, chk3 = first_free(HAND, gs, p_am, R_wm, np.concatenate([scene, np.array(blocks)]), part_a)
    assert g3 is None and plan3 is None and len(chk3["skipped"]) == len(gs)


def test_plan_measures_a_noisy_captured_floor_as_its_plane(sample_batch):
    """Stereo puts a floor's points ~1 mm above and below its plane: point by point, a hand
    that clears the floor by more than the margin would be refused. With the capture's floor
    plane, its points are measured as the plane (margin less FLOOR_TOLERANCE_M); obstacles
    above it keep the full margin."""
    from db.store import Store
    from service.plan import FLOOR_TOLERANCE_M, SCENE_MARGIN_M, first_free, plan_grasp

    d, _, _ = sample_batch
    with Store(d / "g.db") as st:
        pid = next(p["id"] for p in st.parts() if p["grasps"] >= 2)
        k = st.grasps(pid)[0]["stable_pose"]
        gs = st.grasps(pid, stable_pose=k)[:1]
        geo = st.geometry(pid)
        R_wm = np.asarray(next(s["rotation"] for s in st.stable_poses(pid) if s["stable_pose"] == k))
    n, h = CLR.mesh_floor(R_wm, geo["vertices"])
    p_am = np.array([0.5, 0.1, -h])
    part_a = np.asarray(geo["points"]) @ R_wm.T + p_am
    # the hand's height above z = 0 (the resting floor): the plane alone, no points
    _, _, c0 = first_free(HAND, gs, p_am, R_wm, np.zeros((0, 3)), part_a, floor=[0.0, 0.0, 1.0, 0.0])
    f0 = c0["floor_m"]
    assert f0 >= SCENE_MARGIN_M - 1e-9  # the batch keeps the margin to the resting floor
    rng = np.random.default_rng(0)
    xy = np.stack(np.meshgrid(np.linspace(0.3, 0.7, 60), np.linspace(-0.1, 0.3, 60)), -1).reshape(-1, 2)

    def floor_at(z):  # a plane at height z and its stereo points, +-1 mm of noise
        return [0.0, 0.0, 1.0, -z], np.c_[xy, z + rng.uniform(-0.001, 0.001, len(xy))]

    # the plane 0.5 mm under the hand's margin: every noisy point is the floor's, measured as the plane
    z = f0 - SCENE_MARGIN_M - 0.0005
    plane, pts = floor_at(z)
    g1, _, c1 = first_free(HAND, gs, p_am, R_wm, pts, part_a, floor=plane)
    assert g1 is not None and c1["points"] == 0
    assert c1["floor_m"] == pytest.approx(SCENE_MARGIN_M + 0.0005, abs=1e-9)
    # the plane higher than the tolerance allows: refused, with the floor clearance reported
    plane2, pts2 = floor_at(f0 - SCENE_MARGIN_M + FLOOR_TOLERANCE_M + 0.0005)
    g2, _, c2 = first_free(HAND, gs, p_am, R_wm, pts2, part_a, floor=plane2)
    assert g2 is None
    assert c2["skipped"][0]["floor_m"] == pytest.approx(SCENE_MARGIN_M - FLOOR_TOLERANCE_M - 0.0005, abs=1e-9)
    # within the tolerance: accepted
    plane3, pts3 = floor_at(f0 - SCENE_MARGIN_M + FLOOR_TOLERANCE_M - 0.0002)
    assert first_free(HAND, gs, p_am, R_wm, pts3, part_a, floor=plane3)[0] is not None
    # a point above the floor's band is an obstacle with the full margin: one on finger 0's links 4-5 refuses
    hp = plan_grasp(gs[0], p_am, R_wm)["hand_pose"]
    L = np.asarray(jg.finger_links(HAND, 0, np.asarray(gs[0]["fingers"][0]["joints"])))
    obst = (0.5 * (L[3] + L[4])) @ np.asarray(hp["rotation"]).T + np.asarray(hp["position_m"])
    assert obst[2] > z + 0.003
    g4, _, c4 = first_free(HAND, gs, p_am, R_wm, np.concatenate([pts, obst[None]]), part_a, floor=plane)
    assert g4 is None and c4["skipped"][0]["clearance_m"] < 0
    # stereo smear: a point of the capture's part cluster off the model's surface, on the hand's
    # capsule sample nearest the part (outside the pad patch): an obstacle unless given as the part's
    from jaxgrasp.collision import capsule_samples

    x, _, patch = capsule_samples(HAND, 0, np.asarray(gs[0]["fingers"][0]["joints"]))
    x_a = x[~patch] @ np.asarray(hp["rotation"]).T + np.asarray(hp["position_m"])
    dm = np.min(np.linalg.norm(x_a[:, None] - part_a[None], axis=2), axis=1)
    smear = x_a[np.argmin(dm)]
    assert 0.004 < dm.min() < 0.015  # off the surface by more than the part's own exclusion, within the smear band
    sc = np.concatenate([pts, smear[None]])
    g5, _, c5 = first_free(HAND, gs, p_am, R_wm, sc, part_a, floor=plane)
    assert g5 is None and c5["skipped"][0]["clearance_m"] < 0
    g6, _, c6 = first_free(
        HAND, gs, p_am, R_wm, sc, part_a, floor=plane, part_cloud=np.concatenate([part_a, smear[None]])
    )
    assert g6 is not None and c6["points"] == 0
