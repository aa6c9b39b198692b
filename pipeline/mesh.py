"""Mesh sources: a part's mesh file → its frame Σ_m, mass, surface points with normals, stable poses.

* Loading through trimesh (STL, OBJ, PLY, GLB, …); a scene is merged into one mesh.
* Rejected with a clear error: a file trimesh cannot read as a mesh, an empty mesh, NaN/inf
  vertices, a mesh that is still not watertight after the safe repairs (merging duplicate
  vertices, dropping degenerate and duplicate faces, fixing winding and normals, filling
  small holes), or one with ~zero volume. The centre of mass of a uniform solid needs a
  closed surface, so open meshes are not guessed at.
* Units: the catalog's ``unit`` scales the vertices to metres.
* Σ_m: origin at the centre of mass (uniform density), axes of the mesh file (docs/contracts.md, Frames).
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


def load_mesh_part(part_id: str, path, scale: float = 1.0, mass_kg=None, density_kg_m3=None, n_points: int = 4000,
                   seed: int = 0) -> MeshPart:  # fmt: skip
    """Load, check and repair the mesh at ``path`` and put it in Σ_m (see the module docstring).

    scale : metres per file unit; mass_kg, or else density_kg_m3 × volume, gives the mass;
    n_points surface samples (seeded by ``seed``). Raises MeshError naming the part and the file.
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
    if not m.is_watertight:
        raise MeshError(
            f"{where}: not watertight after repair (open surface): the centre of mass and the stable poses need a closed solid"
        )
    trimesh.repair.fix_winding(m)
    trimesh.repair.fix_normals(m)
    if m.volume <= 1e-12:
        raise MeshError(f"{where}: zero volume")
    com = np.asarray(m.center_mass, float)
    m.apply_translation(-com)
    mass = float(mass_kg) if mass_kg is not None else float(density_kg_m3) * float(m.volume)
    if not (mass > 0 and np.isfinite(mass)):
        raise MeshError(f"{where}: mass: must be > 0 (mass_kg or density_kg_m3 x volume), got {mass}")
    pts, face = trimesh.sample.sample_surface(m, n_points, seed=seed)
    normals = -np.asarray(m.face_normals[face], float)
    return MeshPart(m, mass, np.asarray(pts, float), normals, com, tuple(repaired))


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
