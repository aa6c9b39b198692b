"""Mesh sources: a part's mesh file → its frame Σ_m, mass, surface points with normals, stable poses.

* Loading through trimesh (STL, OBJ, PLY, GLB, …); a scene is merged into one mesh.
* Rejected with a clear error: a file trimesh cannot read as a mesh, an empty mesh, NaN/inf
  vertices, a mesh whose faces are all degenerate, or one without volume (its convex hull
  flat: no solid to rest or be grasped).
* Safe repairs first: merging duplicate vertices, dropping degenerate and duplicate faces,
  filling small holes, fixing winding and normals.
* **Open meshes** (still not watertight after the repairs: many CAD exports and scans, e.g. a
  brick open underneath) are accepted: the grasps need only the surface, the stable poses
  only the convex hull and the centre of mass. The centre of mass is the catalog's ``com_m``
  when given, else the centroid of the convex hull as a uniform solid (as the capture path
  does for clouds); the mass is the catalog's ``mass_kg``, else density_kg_m3 × the hull's
  volume. ``MeshPart.open_surface`` says so, and the part's record then reads
  ``mass_properties: estimated``. Each connected piece of an open surface is oriented with
  its normals away from the centre of mass (no inside is defined otherwise).
* Units: the catalog's ``unit`` scales the vertices to metres.
* Σ_m: origin at the centre of mass (uniform density, or as above), axes of the mesh file (docs/contracts.md, Frames).
* Mass: the catalog's mass_kg, else density_kg_m3 × volume.
* Surface points: area-weighted samples with the faces' *inward* normals (the finger pushes
  along +n), deterministic for a given seed.
* Stable resting poses (trimesh's quasi-static topple analysis) with their probabilities.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np


class MeshError(ValueError):
    """A mesh that cannot be used (the message names the part and the file)."""


@dataclasses.dataclass(frozen=True)
class MeshPart:
    """A part from a mesh, in Σ_m (SI)."""

    mesh: object  #: trimesh.Trimesh in Σ_m [m]
    mass_kg: float
    points: np.ndarray  #: (P, 3) surface samples in Σ_m [m]
    normals: np.ndarray  #: (P, 3) inward unit normals
    com_in_file: np.ndarray  #: (3,) the centre of mass in the file's frame [m]
    repaired: tuple  #: what the safe repairs changed (messages)
    open_surface: bool = False  #: not watertight: centre of mass and mass estimated (see the module)


def load_mesh_part(part_id: str, path, scale: float = 1.0, mass_kg=None, density_kg_m3=None, n_points: int = 4000,
                   seed: int = 0, com_m=None) -> MeshPart:  # fmt: skip
    """Load, check and repair the mesh at ``path`` and put it in Σ_m (see the module docstring).

    scale : metres per file unit; mass_kg, or else density_kg_m3 × volume, gives the mass;
    n_points surface samples (seeded by ``seed``); com_m : (3,) the centre of mass in the
    file's axes [m] (None: the solid's, or for an open mesh its convex hull's). Raises
    MeshError naming the part and the file.
    """
    import trimesh

    path = Path(path)
    where = f"{part_id}: {path}"
    if not path.is_file():
        raise MeshError(f"{where}: file not found")
    try:
        m = trimesh.load(path, force="mesh", process=False)  # our own checks and repairs follow
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise MeshError(
            f"{where}: not a readable mesh ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no detail'})"
        ) from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0 or len(m.vertices) == 0:
        raise MeshError(f"{where}: empty mesh (no faces)")
    if not np.all(np.isfinite(m.vertices)):
        raise MeshError(f"{where}: vertices contain NaN or inf")
    repaired = []
    m = m.copy()
    m.apply_scale(scale)
    nf = len(m.faces)
    m.merge_vertices()
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    if len(m.faces) < nf:
        repaired.append(f"dropped {nf - len(m.faces)} degenerate or duplicate faces")
    if len(m.faces) == 0:
        raise MeshError(f"{where}: every face is degenerate")
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
        if m.is_watertight:
            repaired.append("filled holes")
    open_surface = not m.is_watertight
    if not open_surface:
        trimesh.repair.fix_winding(m)
        trimesh.repair.fix_normals(m)
    if open_surface or com_m is not None:
        try:
            with np.errstate(all="ignore"):  # a flat hull's centroid divides by its zero volume
                hull = m.convex_hull
                flat = not hull.is_volume or not hull.volume > 1e-12
        except Exception:  # qhull fails on flat or collinear input
            flat = True
        if flat:
            raise MeshError(f"{where}: degenerate: the convex hull has no volume (a flat or line-like surface)")
    if open_surface:
        com = np.asarray(com_m, float) if com_m is not None else np.asarray(hull.center_mass, float)
        _orient_open(m, com)
        volume = float(hull.volume)
        repaired.append(
            "open surface: centre of mass "
            + ("from the catalog (com_m)" if com_m is not None else "from the convex hull")
        )
    else:
        if m.volume <= 1e-12:
            raise MeshError(f"{where}: zero volume")
        com = np.asarray(com_m, float) if com_m is not None else np.asarray(m.center_mass, float)
        volume = float(m.volume)
    if com_m is not None and not _inside_hull(hull, com):
        raise MeshError(f"{where}: com_m: {list(map(float, com_m))} m lies outside the part's convex hull")
    m.apply_translation(-com)
    mass = float(mass_kg) if mass_kg is not None else float(density_kg_m3) * volume
    if not (mass > 0 and np.isfinite(mass)):
        raise MeshError(f"{where}: mass: must be > 0 (mass_kg or density_kg_m3 x volume), got {mass}")
    pts, face = trimesh.sample.sample_surface(m, n_points, seed=seed)
    normals = -np.asarray(m.face_normals[face], float)
    return MeshPart(m, mass, np.asarray(pts, float), normals, com, tuple(repaired), open_surface)


def _orient_open(m, com: np.ndarray) -> None:
    """Orient an open surface in place: consistent winding within each connected piece, each
    piece flipped so that its area-weighted normals point away from ``com`` (3,)."""
    import trimesh

    trimesh.repair.fix_winding(m)
    flip = np.zeros(len(m.faces), bool)
    w = m.area_faces * np.einsum("ij,ij->i", m.face_normals, m.triangles_center - com)
    for piece in trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(m.faces))):
        piece = np.asarray(piece, int)
        flip[piece] = w[piece].sum() < 0
    if flip.any():
        f = m.faces.copy()
        f[flip] = f[flip][:, ::-1]
        m.faces = f


def _inside_hull(hull, p: np.ndarray) -> bool:
    """p (3,) inside (or on) the convex hull: every facet's plane has it on the inner side."""
    d = np.einsum("ij,j->i", hull.face_normals, p) - np.einsum("ij,ij->i", hull.face_normals, hull.triangles_center)
    return bool(np.all(d <= 1e-9 * max(1.0, float(np.abs(hull.vertices).max()))))


def stable_poses(part: MeshPart, max_poses: int = 4, min_probability: float = 0.02):
    """The part's stable resting poses: list of (R_wm (3, 3), probability), most likely first.

    R_wm rotates Σ_m into a world frame whose +Z is up, with the part resting on the
    floor z = const. Poses less likely than ``min_probability`` are dropped; at most
    ``max_poses`` are kept, and the probabilities of the kept ones are reported as computed
    (they need not sum to 1).
    """
    import trimesh

    T, prob = trimesh.poses.compute_stable_poses(part.mesh, center_mass=np.zeros(3))
    order = np.argsort(-np.asarray(prob))
    out = []
    for k in order[:max_poses]:
        if prob[k] < min_probability:
            break
        out.append((np.asarray(T[k])[:3, :3].copy(), float(prob[k])))
    return out


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: Sorted vertex heights compared first when stable poses are merged into classes.
SIGNATURE_HEIGHTS = 32
#: Points of a pose with which :func:`pose_symmetry` screens the candidate yaws at once.
SCREEN_POINTS = 16


#: The rotations of the yaws tried when a footprint is round (no principal axis): a 1° grid.
_RZ_GRID = np.stack([_rz(t) for t in np.radians(np.arange(360.0))])


class _PoseView:
    """A resting pose's vertex set as pose_symmetry compares it: the vertices rotated by R
    (n, 3), their sorted heights, the footprint's principal axis (angle, whether it has one)
    and, built when first needed, the rim the yaws are screened with and a KD-tree of the
    vertices (a pose is compared with several classes and a class with many poses; each
    needs them once)."""

    def __init__(self, V: np.ndarray, R: np.ndarray):
        self.R = R
        self.X = V @ R.T
        self.heights = np.sort(self.X[:, 2])
        w, v = np.linalg.eigh(np.cov(self.X[:, :2].T))
        self.angle, self.elongated = np.arctan2(v[1, 1], v[0, 1]), w[1] > 1.01 * max(w[0], 1e-18)
        self._tree = None
        self._rim = None

    @property
    def rim(self) -> np.ndarray:
        """The :data:`SCREEN_POINTS` vertices farthest from the yaw axis (k, 3), farthest first:
        where a wrong yaw moves a point most."""
        if self._rim is None:
            X = self.X
            self._rim = X[np.argsort(-np.hypot(X[:, 0], X[:, 1]), kind="stable")[:SCREEN_POINTS]]
        return self._rim

    @property
    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.X)
        return self._tree


def pose_symmetry(
    V: np.ndarray, R_k: np.ndarray, R_j: np.ndarray, tol: float, screen: bool = True
) -> np.ndarray | None:
    """A rotation S of Σ_m that maps the vertex set V (n, 3) (Σ_m, origin at the centre of
    mass) onto itself and takes resting pose R_j to R_k up to a yaw (S = R_kᵀ R_z(θ) R_j), or
    None: then the two poses are different ways of landing, not one seen turned.

    Why vertices: a symmetry of the mesh maps its vertex set onto itself whatever the
    triangulation. The yaw θ comes from the footprints' principal axes (two candidates), or a
    1° grid when the footprint is round; each candidate is checked point by point (tol [m]).
    screen : False checks every candidate yaw with every point, one after another (the
    reference the screened search is tested against; the same answer)."""
    return _symmetry(_PoseView(V, R_k), _PoseView(V, R_j), tol, screen)


def _symmetry(a: _PoseView, b: _PoseView, tol: float, screen: bool = True) -> np.ndarray | None:
    """:func:`pose_symmetry` of two views (a: the class, b: the pose)."""
    if not np.allclose(a.heights, b.heights, atol=tol):  # heights are yaw-invariant
        return None
    if a.elongated and b.elongated:
        Rz = np.stack([_rz(a.angle - b.angle), _rz(a.angle - b.angle + np.pi)])
    else:
        Rz = _RZ_GRID
    B = b.X
    # Every point must land within tol, so a yaw that fails for a few points fails: the yaws
    # are screened at once with the point farthest from the yaw axis, the survivors with the
    # next ones of the pose's rim, and only theirs are checked point by point, in order.
    if screen:
        sub = b.rim
        for pts in (sub[:1], sub[1:]):
            if not len(Rz) or not len(pts):
                break
            d, _ = a.tree.query(np.einsum("tij,pj->tpi", Rz, pts).reshape(-1, 3))
            # with a hair of slack: the screen's rounding must not reject what the check accepts
            Rz = Rz[d.reshape(len(Rz), -1).max(axis=1) <= tol * (1.0 + 1e-6)]
    for Rz_t in Rz:
        d, _ = a.tree.query(B @ Rz_t.T)
        if d.max() <= tol:
            return a.R.T @ Rz_t @ b.R
    return None


def stable_pose_classes(part: MeshPart, min_probability: float = 0.01, max_poses: int = 4) -> list[dict]:
    """The part's distinct ways of landing: [{"rotation" R_wm (3, 3), "probability", "symmetries"
    [S (3, 3), ...]}], most likely first.

    trimesh lists every resting face; poses that a rotation symmetry of the part maps onto
    each other (a box on its top or on its bottom face, a sleeve lying on its side at any of
    its facets) look the same to a camera and take the same grasps, so they are one class:
    its probability is the sum of its members', and ``symmetries`` holds, per other member j,
    the S with R_j = R_z(θ)·R_wm·S (so S·(R_jᵀ e_z) = R_wmᵀ e_z). Classes less likely than
    ``min_probability`` are dropped; at most ``max_poses`` are kept (the later members of kept
    classes still count to their probability)."""
    import trimesh

    T, prob = trimesh.poses.compute_stable_poses(part.mesh, center_mass=np.zeros(3))
    V = np.asarray(part.mesh.vertices, float)
    tol = 1e-4 * max(float(np.linalg.norm(V.max(0) - V.min(0))), 1e-9)
    # A pose can only be a turned copy of a class whose sorted vertex heights match its own
    # (pose_symmetry's first test); the same test on a few of those heights, against every
    # class at once, leaves pose_symmetry only the classes that can match (a round part has
    # thousands of resting faces, and each one-by-one test costs a sort and a yaw search).
    pick = np.unique(np.linspace(0, len(V) - 1, SIGNATURE_HEIGHTS).astype(int))
    order = np.argsort(-np.asarray(prob), kind="stable")
    members: list[dict] = []  # in order of creation: the first max_poses are the kept classes
    views: list[_PoseView] = []  # theirs, for pose_symmetry
    signatures = np.empty((len(order), len(pick)))  # their height samples, row by row
    for k in order:
        R = np.asarray(T[k])[:3, :3].copy()
        sig = np.sort(V @ R[2])[pick]
        n = len(members)
        view = None
        for j in np.flatnonzero(np.isclose(signatures[:n], sig, atol=tol).all(axis=1)):
            c = members[j]  # in order: the first class that matches takes the pose
            view = view or _PoseView(V, R)
            S = _symmetry(views[j], view, tol)
            if S is not None:
                c["symmetries"].append(S)
                c["probability"] += float(prob[k])
                break
        else:
            members.append({"rotation": R, "probability": float(prob[k]), "symmetries": []})
            views.append(view or _PoseView(V, R))
            signatures[n] = sig
    classes = members[:max_poses]
    classes.sort(key=lambda c: -c["probability"])  # a class's members raise its probability
    return [c for c in classes if c["probability"] >= min_probability]
