"""Rerun recordings of the grasp database: every part, its candidates and its best grasps.

:func:`write_part_recording` (``graspdb inspect``) and :func:`write_run_recording`
(``graspdb precompute --rrd``, ``graspdb demo``) read a :class:`db.store.Store` and write an
``.rrd`` file with rerun's file sink only: no viewer, no network (tests and CI run headless).
Open it with ``rerun FILE.rrd`` (``pip install rerun-sdk==`` the version in ``rerun.__version__``).

Everything 3-D is drawn in the hand frame Σ_h (m), Y_h down (the fingers and gravity point along
+Y_h). Forces are drawn at :data:`FORCE_SCALE_M_PER_N` metres per newton, so a force arrow, its
finger's constraint polyhedron and the disturbance ellipsoid share one scale. Entity tree, for
each part ``P = /parts/<part_id>`` (timeline ``grasp``: the k-th best grasp listed, 1-based, by ξ):

    P/hand                      ViewCoordinates RIGHT_HAND_Y_DOWN (static)
    P/hand/part                 Transform3D Σ_m -> Σ_h of the grasp (x_h = R x_m + p)
    P/hand/part/mesh | cloud    Mesh3D or Points3D in Σ_m (static, decimated to a bound)
    P/hand/part/candidates      Points3D in Σ_m: the evaluated contact sets of the grasp's
                                stable pose (best first, at most ``max_candidates``), coloured by
                                their margin V (viridis, low to high; infeasible ones grey)
    P/hand/contacts             Points3D (4): the chosen contacts, labelled by finger
    P/hand/normals              Arrows3D (4): inward normals, NORMAL_LENGTH_M long
    P/hand/forces               Arrows3D (4): optimal forces f_i [N] × FORCE_SCALE_M_PER_N
    P/hand/polyhedra/finger-<i> Mesh3D: finger i's constraint polyhedron (force space,
                                × FORCE_SCALE_M_PER_N) with its apex at the contact
    P/hand/gravity              Arrows3D (1): m·g at the centre of mass, same scale
    P/hand/ellipsoid            Ellipsoids3D (1): the disturbance ellipsoid at the centre of mass,
                                half-sizes d_min·σ_k [N] × FORCE_SCALE_M_PER_N, axes U
    P/hand/fingers              LineStrips3D (4): each finger's links from FK at the grasp's
                                joints, base -> q1 slide -> joint 3 -> joint 4 -> link 5 -> pad
                                (:func:`finger_links`); ends at the contact
    P/hand/capsules             Capsules3D (16): each finger's four link capsules (link 2, link 3,
                                links 4-5, pad holder; radii of the hand file), in the finger's
                                colour, RED where the capsule comes within the margin of the part
                                or the floor (the label gives its clearance in mm)
    P/hand/object_area          LineStrips3D: outline of the object area (eq. 32) in the plane
                                Y_h = p_m,y: the centre-of-mass positions (X_h, Z_h) at which every
                                finger reaches its contact (same orientation, q_s, normals)
    P/hand/robust/holding       Points3D: the contacts of the grasp's robust samples
                                (jaxgrasp.robust) that hold, in green; the sampled part is
                                displaced, so they scatter around the planned contacts
    P/hand/robust/failing       Points3D: those of the samples that do not hold, in red
    P/robust/xi_N               BarChart on ``grasp``: histogram of the samples' ξ [N] (a sample
                                that does not hold counts as 0 N), bins in P/grasp's text
    P/grasp                     TextDocument (markdown): the grasp's record in short
    P/xi_N                      Scalars on ``grasp``: ξ of the k-th grasp (the part's ξ distribution)
    P/history/V_N/grasp-<k>     Scalars on ``iteration``: the stored V per synthesis stage

The 3-D view opens framed on the part of the best grasp, with the polyhedra and the ellipsoid
hidden (at FORCE_SCALE_M_PER_N they are larger than the part), and the candidates and the link
capsules too (:data:`HIDDEN_AT_FIRST`; a click on their eye in the viewer's blueprint panel
shows them): the part, contacts, forces, fingers and robust samples come first.
The robust samples use the uncertainty model stored with the part's run (its catalog's; the
defaults of jaxgrasp.robust for stores written before it was stored).

The scene entities carry both timelines (grasp = k, iteration = 0, logged worst first), so on
the ``iteration`` timeline the 3-D view shows the best grasp beside the history curves.
For a run, also ``/run/xi_best_N`` (BarChart: the best ξ per part, parts in id order, named in
``/run/parts``, a TextDocument) and ``/run/xi_N/<part_id>`` (Scalars on ``grasp``: every grasp's ξ).

The optimization history stores V only (per stage: "grid", "gradient (44)", "contacts (45)");
ξ is the final grasp's (ξ = V·σ_min, with σ of the final configuration), not a per-stage series.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxgrasp.polyhedron import DEFAULT_MODE, RENAMED_MODES, constraint_polyhedron

#: Drawing scale of forces (arrows, polyhedra, ellipsoid, gravity) [m per N].
FORCE_SCALE_M_PER_N = 1e-3
#: Length of the drawn contact normals [m].
NORMAL_LENGTH_M = 0.02
#: Application id of the recordings.
APP_ID = "graspdb"

FINGER_COLORS = np.array([[230, 80, 60], [60, 160, 230], [80, 190, 90], [230, 170, 40]], np.uint8)
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)


class GraspScene(NamedTuple):
    """What is drawn for one stored grasp, recomputed from its record (SI, Σ_h unless named)."""

    R: np.ndarray  #: (3, 3) Σ_m -> Σ_h rotation
    p: np.ndarray  #: (3,) centre of mass [m]
    contacts: np.ndarray  #: (4, 3) [m]
    normals: np.ndarray  #: (4, 3) inward unit normals
    forces: np.ndarray  #: (4, 3) optimal forces [N]
    gravity: np.ndarray  #: (3,) m·g [N]
    links: np.ndarray  #: (4, 6, 3) finger link points, base first, pad (= contact) last [m]
    polyhedra: list  #: 4 × (vertices (n, 3) [N], triangles (t, 3) int) or None
    half_sizes_N: np.ndarray  #: (3,) d_min·σ_k [N] (the stored σ)
    axes: np.ndarray  #: (3, 3) ellipsoid axes U (columns, right-handed), recomputed
    area_segments: np.ndarray  #: (s, 2, 3) object-area outline segments [m] (s may be 0)
    capsule_clearance: np.ndarray | None = None  #: (4, 4) per finger and capsule [m], or None


# ----------------------------------------------------------------------------- geometry


def finger_links(hand, i: int, q) -> np.ndarray:
    """Link points of finger i at joints q (5,) in Σ_h: (6, 3) [m], pad last
    (:func:`jaxgrasp.finger_links`, as numpy)."""
    from jaxgrasp.collision import finger_links as links

    return np.asarray(links(hand, i, np.asarray(q, float)))


def polyhedron_mesh(A, b, interior) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounded polyhedron {f : A f <= b} as a triangle mesh, or None if it cannot be built.

    A (R, 3), b (R,) (padding rows a = 0, b = +inf are dropped); interior (3,) a point strictly
    inside (the optimal force when the margin is positive). Returns (vertices (n, 3),
    triangles (t, 3) int, outward-oriented).
    """
    from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

    A, b = np.asarray(A, float), np.asarray(b, float)
    keep = np.isfinite(b) & (np.linalg.norm(A, axis=1) > 0)
    A, b = A[keep], b[keep]
    x = np.asarray(interior, float)
    if len(A) < 4 or not np.all(A @ x < b):
        return None
    try:
        V = HalfspaceIntersection(np.c_[A, -b], x).intersections
        hull = ConvexHull(V)
    except (QhullError, ValueError):  # degenerate (flat) polyhedron: nothing sensible to draw
        return None
    V = hull.points[hull.vertices]
    remap = -np.ones(len(hull.points), int)
    remap[hull.vertices] = np.arange(len(hull.vertices))
    T = remap[hull.simplices]
    c = V.mean(axis=0)
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    flip = np.einsum("ij,ij->i", n, V[T[:, 0]] - c) < 0
    T[flip] = T[flip][:, ::-1]
    return V, T


def object_area_segments(hand, contacts_h, normals_h, q_s, p, half_width=0.06, step=0.001) -> np.ndarray:
    """Outline of the object area (eq. 32) around a grasp, in Σ_h: (s, 2, 3) segments [m].

    The region of centre-of-mass positions p + (d_x, 0, d_z) at which every finger i still
    reaches its contact (moved by d, same normal, height and q_s), read from the IK rasters of
    :func:`jaxgrasp.reach.finger_area` (the same rasters the synthesis builds its pieces from),
    restricted to the connected piece holding d = 0, outlined along the raster cells.
    """
    from scipy import ndimage

    from jaxgrasp import reach

    q1 = [float(q_s[0]), float(q_s[1]), 0.0, 0.0]
    m = int(np.rint(half_width / step))
    inside = np.ones((2 * m + 1, 2 * m + 1), bool)
    for i in range(4):
        area = reach.finger_area(hand, i, contacts_h[i], normals_h[i], half_width, step, q1[i])
        X, Z, valid = area.grid
        anchor = np.asarray(contacts_h[i], float)[[0, 2]] - q1[i] * area.shift
        ia, ja = (int(v) for v in np.rint((anchor - [X[0], Z[0]]) / step))
        k = np.arange(-m, m + 1)
        ix, jz = ia + k[:, None], ja + k[None, :]
        ok = (ix >= 0) & (ix < len(X)) & (jz >= 0) & (jz < len(Z))
        inside &= ok & valid[np.clip(ix, 0, len(X) - 1), np.clip(jz, 0, len(Z) - 1)]
    lab, _ = ndimage.label(inside)
    if not inside[m, m]:
        return np.zeros((0, 2, 3))
    region = lab == lab[m, m]
    pad = np.pad(region, 1)
    segs = []
    h = step / 2
    for (dx, dz), corners in (((-1, 0), ((-h, -h), (-h, h))), ((1, 0), ((h, -h), (h, h))),
                              ((0, -1), ((-h, -h), (h, -h))), ((0, 1), ((-h, h), (h, h)))):  # fmt: skip
        edge = region & ~pad[1 + dx : 1 + dx + region.shape[0], 1 + dz : 1 + dz + region.shape[1]]
        ii, jj = np.nonzero(edge)
        cx, cz = (ii - m) * step, (jj - m) * step
        for (ax, az), (bx, bz) in [corners]:
            segs.append(
                np.stack(
                    [np.c_[cx + ax, np.zeros_like(cx), cz + az], np.c_[cx + bx, np.zeros_like(cx), cz + bz]], axis=1
                )
            )
    s = np.concatenate(segs) if segs else np.zeros((0, 2, 3))
    return s + np.asarray(p, float)


def grasp_scenes(
    hand,
    grasps: list[dict],
    mu: float,
    K: int = 8,
    mode: str = DEFAULT_MODE,
    object_area: bool = True,
    geometry: dict | None = None,
    floors: dict | None = None,
) -> list[GraspScene]:
    """Recompute what is drawn for each stored grasp record (docs/contracts.md, "The grasp
    record"); batched per call.

    The polyhedra are the synthesis's own (:func:`jaxgrasp.polyhedron.constraint_polyhedron` of
    ``mode`` with the Jacobian at the stored joints, mapped to Σ_h);
    the ellipsoid's axes come from :func:`jaxgrasp.disturbance_ellipsoid`, its half-sizes from
    the stored d_min and σ. With the part's ``geometry`` (and ``floors`` {pose: (n, h)} in Σ_m),
    each capsule's clearance is computed (:func:`pipeline.clearance.capsule_clearances`).
    """
    import jaxgrasp as jg

    if not grasps:
        return []
    N = len(grasps)
    R = np.array([g["object_in_hand"]["rotation"] for g in grasps], float)
    p = np.array([g["object_in_hand"]["position_m"] for g in grasps], float)
    c_m = np.array([[f["contact_part_m"] for f in g["fingers"]] for g in grasps], float)
    n_m = np.array([[f["normal_part"] for f in g["fingers"]] for g in grasps], float)
    forces = np.array([[f["force_hand_N"] for f in g["fingers"]] for g in grasps], float)
    joints = np.array([[f["joints"] for f in g["fingers"]] for g in grasps], float)
    contacts = p[:, None, :] + np.einsum("nij,nkj->nki", R, c_m)
    normals = np.einsum("nij,nkj->nki", R, n_m)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    margin = np.array([g["quality"]["margin_N"] for g in grasps], float)
    sigma = np.array([g["quality"]["sigma"] for g in grasps], float)

    tau_max = np.asarray(hand.tau_max)
    JT = np.zeros((N, 4, 4, 3))
    for i in range(4):
        J = np.asarray(jg.finger_jacobian(hand, i, joints[:, i]))  # (N, 3, 5) in Σ_i0
        JT[:, i] = np.swapaxes(J[:, :, 1:], -1, -2) @ np.asarray(hand.R_h_i0)[i].T
    A, b = constraint_polyhedron(normals, np.full((N, 4), float(mu)), K, JT, np.broadcast_to(tau_max, (N, 4, 4)), mode)
    A, b = np.asarray(A), np.asarray(b)
    ell = jg.disturbance_ellipsoid(contacts, p, margin)
    out = []
    for n, g in enumerate(grasps):
        U = np.asarray(ell.axes[n], float).copy()
        if np.linalg.det(U) < 0:
            U[:, 2] *= -1.0
        links = np.stack([finger_links(hand, i, joints[n, i]) for i in range(4)])
        polys = [polyhedron_mesh(A[n, i], b[n, i], forces[n, i]) for i in range(4)]
        segs = (
            object_area_segments(hand, contacts[n], normals[n], g["prismatic_m"], p[n])
            if object_area
            else np.zeros((0, 2, 3))
        )
        cc = None
        if geometry is not None:
            from pipeline.clearance import capsule_clearances

            cc = capsule_clearances(hand, g, geometry, (floors or {}).get(int(g.get("stable_pose", 0))))
        out.append(GraspScene(R[n], p[n], contacts[n], normals[n], forces[n], np.asarray(g["gravity_hand_N"], float), links, polys,
                              margin[n] * sigma[n], U, segs, cc))  # fmt: skip
    return out


def decimate_mesh(vertices, faces, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering to at most ``max_faces`` triangles: vertices snapped to a grid (cell
    doubled until the bound holds), merged, degenerate and repeated triangles dropped."""
    V, F = np.asarray(vertices, float), np.asarray(faces, np.int64)
    if len(F) <= max_faces:
        return V, F
    cell = float(np.max(np.ptp(V, axis=0))) / 256
    while True:
        key = np.floor((V - V.min(axis=0)) / cell).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        G = inv[F]
        G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 0] != G[:, 2])]
        G = G[np.sort(np.unique(np.sort(G, axis=1), axis=0, return_index=True)[1])]
        if len(G) <= max_faces:
            sums = np.zeros((inv.max() + 1, 3))
            np.add.at(sums, inv, V)
            cnt = np.bincount(inv).astype(float)
            return sums / cnt[:, None], G
        cell *= 2


def _colormap(x: np.ndarray) -> np.ndarray:
    """Viridis-like colours (n, 3) uint8 for x in [0, 1]."""
    t = np.clip(x, 0, 1) * (len(_VIRIDIS) - 1)
    k = np.minimum(t.astype(int), len(_VIRIDIS) - 2)
    f = (t - k)[:, None]
    return ((1 - f) * _VIRIDIS[k] + f * _VIRIDIS[k + 1]).round().astype(np.uint8)


def candidate_colors(margin: np.ndarray) -> np.ndarray:
    """Colours (C, 3) uint8 of candidate sets by margin: viridis over the feasible range, grey
    for the infeasible (margin -inf or <= 0)."""
    m = np.asarray(margin, float)
    ok = np.isfinite(m) & (m > 0)
    col = np.full((len(m), 3), 150, np.uint8)
    if ok.any():
        lo, hi = m[ok].min(), m[ok].max()
        col[ok] = _colormap((m[ok] - lo) / (hi - lo) if hi > lo else np.ones(ok.sum()))
    return col


# ----------------------------------------------------------------------------- recording


def _rr():
    # The SDK's own telemetry (OpenTelemetry tracing, rerun-sdk 0.41 ``rerun._tracing``) runs only
    # with TELEMETRY_ENABLED=true; keep it off unless a user asked for it. Usage analytics live in
    # the viewer (``rerun analytics disable``) and are not started by a file sink (tested).
    os.environ.setdefault("TELEMETRY_ENABLED", "false")
    import rerun as rr
    import rerun.blueprint as rrb

    if not hasattr(rr, "Scalars"):  # the logging API used here (rr.Scalars, set_time) is 0.23+
        raise ValueError(
            f"rerun-sdk {rr.__version__} is too old for graspdb's recordings: pip install rerun-sdk==0.41.0"
        )
    return rr, rrb


def blueprint(part_ids: list[str], run: bool, frames: dict | None = None):
    """The layout: one tab per part (3-D grasp view | V history over the stages, ξ per grasp,
    the ξ distribution of the grasp's robust samples and the grasp's summary) and, for a run, a
    first tab with the bar chart of the best ξ per part beside every part's ξ distribution.

    frames: {part_id: (look_target (3,), eye position (3,))} in Σ_h [m] (:func:`part_frame`):
    the 3-D view's initial eye. The entities of :data:`HIDDEN_AT_FIRST` start hidden."""
    _, rrb = _rr()
    tabs = []
    if run:
        tabs.append(rrb.Horizontal(rrb.BarChartView(origin="/run/xi_best_N", name="best ξ per part [N]"),
                                   rrb.Vertical(rrb.TimeSeriesView(origin="/run/xi_N", name="ξ by grasp, per part [N]"),
                                                rrb.TextDocumentView(origin="/run/parts", name="parts")), name="run"))  # fmt: skip
    for pid in part_ids:
        P = f"/parts/{pid}"
        eye = None
        if frames and pid in frames:
            target, position = frames[pid]
            eye = rrb.EyeControls3D(
                position=[float(v) for v in position], look_target=[float(v) for v in target], eye_up=[0.0, -1.0, 0.0]
            )  # fmt: skip  (Y_h points down)
        hidden = {f"{P}/hand/{e}": rrb.EntityBehavior(visible=False) for e in HIDDEN_AT_FIRST}
        tabs.append(rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{P}/hand", name=f"{pid}: grasp in Σ_h", eye_controls=eye, overrides=hidden),
            rrb.Vertical(rrb.TimeSeriesView(origin=f"{P}/history", name="V per synthesis stage [N]"),
                         rrb.TimeSeriesView(origin=f"{P}/xi_N", name="ξ by grasp [N]"),
                         rrb.BarChartView(origin=f"{P}/robust/xi_N", name="robust samples: ξ histogram"),
                         rrb.TextDocumentView(origin=f"{P}/grasp", name="grasp"), row_shares=[2, 1, 1, 2]),
            column_shares=[3, 2], name=pid))  # fmt: skip
    # The selection and time panels start collapsed (the time panel's bar still steps the
    # grasps), so the views get the window; the blueprint panel stays: its eyes show what is hidden.
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(state="collapsed"))


#: Entities of a part's 3-D view (under P/hand) hidden when the recording opens: the polyhedra
#: and the ellipsoid are drawn in force units and are larger than the part, the candidates and
#: the link capsules crowd the contacts and the robust samples.
HIDDEN_AT_FIRST = ("polyhedra", "ellipsoid", "part/candidates", "capsules")


def part_frame(st, part_id: str, grasp: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(look target, eye position) in Σ_h [m] that frame the part as placed by ``grasp``: the
    centre of its bounding box, seen from above and aside at 2.5 times its half-diagonal (the
    fingers reach far above the part; framing on them made the part a speck). None without
    geometry."""
    geo = st.geometry(part_id)
    if geo is None:
        return None
    V = geo["vertices"] if len(geo["vertices"]) else geo["points"]
    if not len(V):
        return None
    R = np.asarray(grasp["object_in_hand"]["rotation"], float)
    p = np.asarray(grasp["object_in_hand"]["position_m"], float)
    Vh = p + np.asarray(V, float) @ R.T
    lo, hi = Vh.min(axis=0), Vh.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.02)
    view = np.array([0.6, -0.55, 0.6])  # from +X, above (-Y_h) and +Z
    return centre, centre + 2.5 * radius * view / np.linalg.norm(view)


def robust_samples(st, part_id: str, grasps: list[dict], hand, K: int, mode: str):
    """The robust metric (:func:`jaxgrasp.robust.robust_evaluate`) of ``grasps`` recomputed with
    the part's stored uncertainty model and geometry, or None (no geometry, or records without
    a robust field)."""
    from jaxgrasp import robust as RB

    geo = st.geometry(part_id)
    if geo is None or not len(geo["points"]) or any("robust" not in g for g in grasps):
        return None
    info = st.part(part_id)
    model = (st.params(part_id) or {}).get("uncertainty")
    if model is None:  # a store from before the model was stored: the defaults
        model = dict(RB.DEFAULTS, **({"com_m": RB.CAPTURE_COM_M} if info["source"] == "capture" else {}))
    u = RB.uncertainty(**dict(model, samples=int(grasps[0]["robust"]["samples"])), where=f"{part_id}: uncertainty")
    poses = {int(sp["stable_pose"]): np.asarray(sp["rotation"], float) for sp in st.stable_poses(part_id)}
    R_hw = np.stack(
        [np.asarray(g["object_in_hand"]["rotation"], float) @ poses[int(g["stable_pose"])].T for g in grasps]
    )
    return RB.robust_evaluate(hand, grasps, geo["points"], geo["normals"], info["mass_kg"], info["friction"], u,
                              R_hw=R_hw, K=K, mode=mode)  # fmt: skip


#: Bins of the ξ histogram of a grasp's robust samples [N].
XI_BINS_N = 20


def _part_params(st, part_id: str) -> dict:
    """K and mode of the part's current version (the store keeps its run parameters)."""
    params = st.params(part_id) or {}
    mode = str(params.get("mode", DEFAULT_MODE))
    # Databases written before the modes were renamed store the old names of the same polyhedra.
    return {"K": int(params.get("K", 8)), "mode": RENAMED_MODES.get(mode, mode)}


def select_grasps(st, part_id: str, stable_pose: int | None, top: int | None) -> list[dict]:
    """The part's grasps, best ξ first (across poses unless ``stable_pose``), at most ``top``."""
    if top is not None and (isinstance(top, bool) or int(top) < 1):
        raise ValueError(f"--top: must be >= 1, got {top!r}")
    if st.part(part_id) is None:
        raise ValueError(f"{part_id}: unknown part")
    if stable_pose is not None:
        poses = [s["stable_pose"] for s in st.stable_poses(part_id)]
        if int(stable_pose) not in poses:
            raise ValueError(f"{part_id}: --stable-pose {stable_pose}: no such stable pose (stored: {poses})")
    gs = sorted(
        st.grasps(part_id, stable_pose=stable_pose), key=lambda g: (-g["quality"]["xi_N"], g["stable_pose"], g["rank"])
    )
    if not gs:
        raise ValueError(
            f"{part_id}: no grasps stored" + (f" for stable pose {stable_pose}" if stable_pose is not None else "")
        )
    return gs if top is None else gs[: int(top)]


def log_part(rec, st, part_id: str, hand=None, stable_pose: int | None = None, top: int | None = 5,
             max_candidates: int = 200, max_faces: int = 20000, max_points: int = 20000, object_area: bool = True) -> dict:  # fmt: skip
    """Log one part under ``/parts/<part_id>`` into the recording stream ``rec``.

    Returns {"grasps": n, "xi_N": [...] (all of the part's grasps, best first)}.
    Raises ValueError for an unknown part, a part without grasps, a bad ``top`` or pose.
    """
    from scipy.spatial.transform import Rotation

    import jaxgrasp as jg

    rr, _ = _rr()
    hand = jg.paper_hand() if hand is None else hand
    chosen = select_grasps(st, part_id, stable_pose, top)
    if chosen[0].get("hand_model", hand.name) != hand.name:
        raise ValueError(f"{part_id}: grasps were made for hand model {chosen[0]['hand_model']!r}, not {hand.name!r}")
    info = st.part(part_id)
    prm = _part_params(st, part_id)
    geo = st.geometry(part_id)
    floors = None
    if geo is not None:
        from pipeline.clearance import mesh_floor

        floors = {
            int(sp["stable_pose"]): mesh_floor(sp["rotation"], geo["vertices"]) for sp in st.stable_poses(part_id)
        }
    scenes = grasp_scenes(hand, chosen, info["friction"], prm["K"], prm["mode"], object_area, geo, floors)
    margin = (st.params(part_id) or {}).get("clearance_margin_m") or 0.003
    rob = robust_samples(st, part_id, chosen, hand, prm["K"], prm["mode"])
    if rob is not None:  # one set of bins for the part's grasps, so their histograms compare
        xi_hold = np.where(rob.holds, rob.xi, 0.0)
        edges = np.linspace(0.0, max(float(xi_hold.max()), 1e-9), XI_BINS_N + 1)
    P = f"parts/{part_id}"
    s = FORCE_SCALE_M_PER_N
    f32 = lambda a: np.asarray(a, np.float32)

    rec.log(f"{P}/hand", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
    if geo is not None and geo["kind"] == "mesh" and len(geo["faces"]):
        V, F = decimate_mesh(geo["vertices"], geo["faces"], max_faces)
        # Translucent: the contacts, forces and samples on the far side show through the part.
        rec.log(f"{P}/hand/part/mesh", rr.Mesh3D(vertex_positions=f32(V), triangle_indices=np.asarray(F, np.uint32),
                                                 albedo_factor=[170, 170, 180, 130]), static=True)  # fmt: skip
    elif geo is not None and len(geo["points"]):
        pts = geo["points"]
        if len(pts) > max_points:
            pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
        rec.log(f"{P}/hand/part/cloud", rr.Points3D(f32(pts), radii=0.001, colors=[170, 170, 180]), static=True)

    all_xi = [g["quality"]["xi_N"] for g in select_grasps(st, part_id, stable_pose, None)]
    # Candidates: logged where the stable pose changes along the grasp timeline (latest-at
    # semantics keep them for the following grasps of the same pose).
    last_pose = None
    for k, g in enumerate(chosen, start=1):
        if g["stable_pose"] == last_pose:
            continue
        last_pose = g["stable_pose"]
        _set_grasp_time(rec, k)
        cand = st.candidates(part_id, g["stable_pose"])
        if cand is not None and len(cand["margin_N"]):
            C, m = cand["contacts_part_m"][:max_candidates], cand["margin_N"][:max_candidates]
            rec.log(f"{P}/hand/part/candidates", rr.Points3D(f32(C.reshape(-1, 3)), radii=0.0015,
                                                             colors=np.repeat(candidate_colors(m), 4, axis=0)))  # fmt: skip
        else:
            rec.log(f"{P}/hand/part/candidates", rr.Clear(recursive=False))
    # The grasps, worst listed first: every scene entity is on both timelines (grasp = k,
    # iteration = 0), so on the iteration timeline the 3-D view shows the best grasp (the last
    # row logged at iteration 0) beside the histories.
    for k in range(len(chosen), 0, -1):
        g, sc = chosen[k - 1], scenes[k - 1]
        _set_grasp_time(rec, k)
        rec.log(f"{P}/hand/part", rr.Transform3D(translation=f32(sc.p), mat3x3=f32(sc.R)))
        labels = [f"finger {i}" for i in range(4)]
        rec.log(f"{P}/hand/contacts", rr.Points3D(f32(sc.contacts), radii=0.003, colors=FINGER_COLORS, labels=labels))
        rec.log(
            f"{P}/hand/normals",
            rr.Arrows3D(origins=f32(sc.contacts), vectors=f32(sc.normals * NORMAL_LENGTH_M), colors=[200, 200, 200]),
        )
        rec.log(f"{P}/hand/forces", rr.Arrows3D(origins=f32(sc.contacts), vectors=f32(sc.forces * s), colors=FINGER_COLORS,
                                                labels=[f"{np.linalg.norm(f):.1f} N" for f in sc.forces]))  # fmt: skip
        for i, poly in enumerate(sc.polyhedra):
            ent = f"{P}/hand/polyhedra/finger-{i}"
            if poly is None:
                rec.log(ent, rr.Clear(recursive=False))
                continue
            V, T = poly
            rec.log(ent, rr.Mesh3D(vertex_positions=f32(sc.contacts[i] + V * s), triangle_indices=np.asarray(T, np.uint32),
                                   albedo_factor=[*FINGER_COLORS[i].tolist(), 60]))  # fmt: skip
        rec.log(
            f"{P}/hand/gravity",
            rr.Arrows3D(
                origins=f32(sc.p[None]), vectors=f32(sc.gravity[None] * s), colors=[120, 120, 120], labels=["m·g"]
            ),
        )
        rec.log(f"{P}/hand/ellipsoid", rr.Ellipsoids3D(centers=f32(sc.p[None]), half_sizes=f32(sc.half_sizes_N[None] * s),
                                                       quaternions=[rr.Quaternion(xyzw=Rotation.from_matrix(sc.axes).as_quat())],
                                                       colors=[[250, 120, 200, 90]], fill_mode="Solid"))  # fmt: skip
        rec.log(f"{P}/hand/fingers", rr.LineStrips3D(f32(sc.links), colors=FINGER_COLORS, radii=0.002, labels=labels))
        rec.log(f"{P}/hand/capsules", capsules(rr, hand, sc, margin))
        if len(sc.area_segments):
            rec.log(f"{P}/hand/object_area", rr.LineStrips3D(f32(sc.area_segments), colors=[255, 200, 0], radii=0.0005))
        else:
            rec.log(f"{P}/hand/object_area", rr.Clear(recursive=False))
        robust_text = ""
        if rob is not None:
            j = k - 1
            held = rob.holds[j]
            for name, sel, color in (("holding", held, [40, 200, 80]), ("failing", ~held, [230, 40, 40])):
                rec.log(f"{P}/hand/robust/{name}", rr.Points3D(f32(rob.contacts_h[j][sel].reshape(-1, 3)), radii=0.0015,
                                                                colors=color))  # fmt: skip
            counts, _ = np.histogram(xi_hold[j], bins=edges)
            rec.log(f"{P}/robust/xi_N", rr.BarChart(counts.astype(np.float64), abscissa=0.5 * (edges[1:] + edges[:-1])))
            robust_text = (
                f"Recomputed here: P(hold) {rob.p_hold[j]:.3f}, ξ_q05 {rob.xi_q05[j]:.2f} N; the histogram's "
                f"{XI_BINS_N} bins span 0 to {edges[-1]:.2f} N (green points: samples that hold, red: those that do not)."
            )
        q = g["quality"]
        rec.log(f"{P}/xi_N", rr.Scalars(q["xi_N"]))
        hist = st.history(g["grasp_id"]) or []
        rec.log(
            f"{P}/grasp", rr.TextDocument(_summary(part_id, k, g, hist, robust_text), media_type=rr.MediaType.MARKDOWN)
        )
        ent = f"{P}/history/V_N/grasp-{k}"
        for it, (_stage, v) in enumerate(hist):
            rec.set_time("iteration", sequence=it)
            rec.log(ent, rr.Scalars(float(v)))
    rec.reset_time()
    return {"grasps": len(chosen), "xi_N": all_xi}


def capsules(rr, hand, sc: GraspScene, margin: float):
    """The 16 link capsules of a scene as one Capsules3D: finger colours, red within the margin."""
    from scipy.spatial.transform import Rotation

    a, b = sc.links[:, 1:5].reshape(-1, 3), sc.links[:, 2:6].reshape(-1, 3)
    d = b - a
    length = np.linalg.norm(d, axis=1)
    z = np.array([0.0, 0.0, 1.0])
    quats = []
    for v, L in zip(d, length):  # the capsule's axis is +Z from its translation
        u = v / L if L > 0 else z
        axis = np.cross(z, u)
        s = np.linalg.norm(axis)
        ang = np.arctan2(s, float(z @ u))
        rv = axis / s * ang if s > 1e-12 else (np.array([np.pi, 0.0, 0.0]) if u[2] < 0 else np.zeros(3))
        quats.append(rr.Quaternion(xyzw=Rotation.from_rotvec(rv).as_quat()))
    colors = np.repeat(FINGER_COLORS, 4, axis=0).copy()
    labels = None
    if sc.capsule_clearance is not None:
        cl = sc.capsule_clearance.reshape(-1)
        colors[cl < margin] = [255, 0, 0]
        labels = [f"{c * 1e3:.1f} mm" if np.isfinite(c) else "" for c in cl]
    radii = np.asarray(hand.link_radius, np.float32).reshape(-1)
    return rr.Capsules3D(lengths=length.astype(np.float32), radii=radii, translations=a.astype(np.float32),
                         quaternions=quats, colors=np.concatenate([colors, np.full((16, 1), 110, np.uint8)], axis=1),
                         labels=labels)  # fmt: skip


def _set_grasp_time(rec, k: int) -> None:
    rec.set_time("grasp", sequence=k)
    rec.set_time("iteration", sequence=0)


def _summary(part_id: str, k: int, g: dict, hist: list, robust_text: str = "") -> str:
    q = g["quality"]
    rb = g.get("robust")
    robust = (
        f"Robust (stored, {rb['samples']} samples): **P(hold) {rb['p_hold']:.3f}** ± {rb['p_hold_se']:.3f}, "
        f"ξ_q05 **{rb['xi_q05_N']:.2f} N**. {robust_text}\n\n"
        if rb
        else ""
    )
    rows = "\n".join(
        f"| {i} | {_v(f['contact_part_m'], 1e3)} | {_v(f['force_hand_N'])} | {_v(f['joints'])} |"
        for i, f in enumerate(g["fingers"])
    )
    return (
        f"## {part_id}: grasp {k} (stable pose {g['stable_pose']}, rank {g['rank']}, id {g['grasp_id']})\n\n"
        f"ξ = **{q['xi_N']:.2f} N**, V* = d_min = {q['margin_N']:.2f} N, σ = {_v(q['sigma'], nd=3)}, "
        f"exact resistance {q['resist_min_N']:.1f} N\n\n"
        f"{robust}"
        f"p_m = {_v(g['object_in_hand']['position_m'], 1e3, 1)} mm in Σ_h, q_s = {_v(g['prismatic_m'], 1e3, 1)} mm\n\n"
        f"history (V per stage, stored): {' → '.join(f'{st} {v:.2f} N' for st, v in hist) or 'not stored'}\n\n"
        f"| finger | contact in Σ_m [mm] | force in Σ_h [N] | joints q1..q5 |\n|---|---|---|---|\n{rows}\n\n"
        f"Drawn at {FORCE_SCALE_M_PER_N * 1e3:g} mm per N (forces, polyhedra, ellipsoid, m·g); the polyhedra "
        f"and the ellipsoid, the candidates and the link capsules are hidden at first (the eye beside them in the "
        f"blueprint panel shows them)."
    )


def _v(x, scale=1.0, nd=2) -> str:
    return "(" + ", ".join(f"{v * scale:.{nd}f}" for v in x) + ")"


def _open(out, part_ids: list[str], run: bool, frames: dict | None = None):
    rr, _ = _rr()
    out = Path(out)
    if out.suffix != ".rrd":
        raise ValueError(f"--out: expected a .rrd file name, got {str(out)!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    import uuid

    rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4(), send_properties=False)
    rec.save(str(out), default_blueprint=blueprint(part_ids, run, frames))  # file sink only: no viewer, no network
    return rec


def _frames(st, first: dict) -> dict:
    """{part_id: part_frame} of each part's first grasp drawn (parts without geometry left out)."""
    out = {pid: part_frame(st, pid, g) for pid, g in first.items()}
    return {pid: f for pid, f in out.items() if f is not None}


def write_part_recording(
    db, part_id: str, out, stable_pose: int | None = None, top: int | None = 5, hand=None, **kw
) -> dict:
    """``graspdb inspect``: one part's best grasps into ``out`` (.rrd).

    Returns {"path", "bytes", "grasps", "seconds"}. ValueError on an unknown part, no grasps,
    a bad ``top``/``stable_pose`` or a missing database.
    """
    from db.store import Store

    t0 = time.perf_counter()
    if not Path(db).exists():
        raise ValueError(f"--db: {db}: no such database")
    with Store(db, readonly=True) as st:
        first = select_grasps(st, part_id, stable_pose, top)[0]  # errors before a file is made
        rec = _open(out, [part_id], run=False, frames=_frames(st, {part_id: first}))
        try:
            r = log_part(rec, st, part_id, hand, stable_pose, top, **kw)
        finally:
            rec.flush()
            rec.disconnect()
    return {"path": str(out), "bytes": os.path.getsize(out), "grasps": r["grasps"], "seconds": time.perf_counter() - t0}


def write_run_recording(db, out, part_ids: list[str] | None = None, top: int | None = 3, hand=None, **kw) -> dict:
    """A run's recording: every part with grasps (or ``part_ids``), its ``top`` best grasps, and
    the run's ξ per part. Parts without grasps are listed in /run/parts and skipped.

    Returns {"path", "bytes", "parts", "grasps", "seconds"}.
    """
    from db.store import Store

    rr, _ = _rr()
    t0 = time.perf_counter()
    if not Path(db).exists():
        raise ValueError(f"--db: {db}: no such database")
    with Store(db, readonly=True) as st:
        parts = (
            st.parts()
            if part_ids is None
            else [st.part(p) or {"id": p, "grasps": 0, "status": "unknown"} for p in part_ids]
        )
        with_grasps = [p["id"] for p in parts if p["grasps"] > 0]
        rec = _open(
            out, with_grasps, run=True, frames=_frames(st, {p: select_grasps(st, p, None, 1)[0] for p in with_grasps})
        )
        n, best, lines = 0, [], []
        try:
            for p in parts:
                if p["id"] not in with_grasps:
                    lines.append(f"| {p['id']} | {p['status']} | 0 | - |")
                    continue
                r = log_part(rec, st, p["id"], hand, None, top, **kw)
                n += r["grasps"]
                best.append(r["xi_N"][0])
                lines.append(f"| {p['id']} | {p['status']} | {len(r['xi_N'])} | {r['xi_N'][0]:.2f} |")
                for k, xi in enumerate(r["xi_N"], start=1):
                    rec.set_time("grasp", sequence=k)
                    rec.log(f"run/xi_N/{p['id']}", rr.Scalars(xi))
                rec.reset_time()
            rec.log("run/xi_best_N", rr.BarChart(np.asarray(best, np.float64)), static=True)
            text = (
                "## Parts of the run (bars in this order)\n\n| part | status | grasps | best ξ [N] |\n|---|---|---|---|\n"
                + "\n".join(lines)
            )
            rec.log("run/parts", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
        finally:
            rec.flush()
            rec.disconnect()
    return {
        "path": str(out),
        "bytes": os.path.getsize(out),
        "parts": len(with_grasps),
        "grasps": n,
        "seconds": time.perf_counter() - t0,
    }


def viewer_command(path) -> list[str]:
    """The command that opens ``path`` in the rerun viewer. ValueError where none can run: no
    ``rerun`` executable next to this Python or on PATH, or (Linux) no display."""
    import shutil
    import sys

    exe = Path(sys.executable).with_name("rerun")
    exe = str(exe) if exe.exists() else shutil.which("rerun")
    if not exe:
        raise ValueError(
            f"--spawn: no rerun viewer installed (pip install rerun-sdk); write {path} without --spawn and open it with: rerun {path}"
        )
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError(
            f"--spawn: no display to open the viewer on; write {path} without --spawn and open it where there is one: rerun {Path(path).name}"
        )
    return [exe, str(path)]


def spawn_viewer(path) -> None:
    """Open ``path`` in the rerun viewer, a separate process (see :func:`viewer_command`)."""
    import subprocess

    subprocess.Popen(viewer_command(path), start_new_session=True)
