"""The bundled sample catalog of `graspdb demo`: factory-like parts the project makes itself.

:func:`write_sample_catalog` writes the meshes (STL, millimetres) and ``catalog.yaml`` into a
folder. The parts, sized for the paper's hand (its finger pairs close on ~100-170 mm):

* ``mirror-shell``: a door-mirror-like housing, a rounded superellipsoid (exponent 6) of
  160 × 90 × 130 mm, 1.2 kg (a plain ellipsoid offers this hand almost no reachable
  opposing contacts);
* ``l-bracket``: a steel L-bracket, 120 × 110 mm legs, 80 mm wide, 8 mm thick (density);
* ``flanged-sleeve``: a turned sleeve, Ø 60 mm body with a Ø 110 mm flange, 120 mm long;
* ``housing-box``: a box-like housing, 150 × 70 × 110 mm, 0.9 kg;
* ``housing-box-scan``: the same housing as a three-view stereo capture, rendered by
  :mod:`pipeline.stereo_render` on a bucket floor beside a bolt (the pipeline must find it,
  estimate its centre of mass and reject the bolt), so its grasps can be compared with those
  of the mesh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _l_prism(leg_a: float, leg_b: float, thick: float, width: float):
    """A watertight L-profile extruded along z: profile in (x, y), fan-triangulated from the
    reflex corner (which sees every other vertex of the L)."""
    import trimesh

    prof = np.array([[thick, thick], [leg_a, thick], [leg_a, 0.0], [0.0, 0.0], [0.0, leg_b], [thick, leg_b]])
    n = len(prof)
    bottom = np.c_[prof, np.zeros(n)]
    top = np.c_[prof, np.full(n, width)]
    V = np.vstack([bottom, top])
    F = []
    for k in range(1, n - 1):  # caps (fan from vertex 0, the reflex corner)
        F.append([0, k + 1, k])
        F.append([n, n + k, n + k + 1])
    for k in range(n):  # sides
        a, b = k, (k + 1) % n
        F.append([a, b, n + b])
        F.append([a, n + b, n + a])
    m = trimesh.Trimesh(V, np.array(F), process=True)
    trimesh.repair.fix_normals(m)
    return m


def sample_meshes() -> dict:
    """The four sample meshes {part id: trimesh.Trimesh}, in millimetres as the STL files hold them."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4).vertices
    s = s / np.sum(np.abs(s) ** 6, axis=1, keepdims=True) ** (1 / 6)  # onto |x|^6 + |y|^6 + |z|^6 = 1
    shell = trimesh.convex.convex_hull(s * np.array([80.0, 45.0, 65.0]))
    sleeve = trimesh.creation.revolve(
        np.array([[0, 0], [55, 0], [55, 12], [30, 12], [30, 120], [0, 120]], float), sections=64
    )
    return {
        "mirror-shell": shell,
        "l-bracket": _l_prism(120.0, 110.0, 8.0, 80.0),
        "flanged-sleeve": sleeve,
        "housing-box": trimesh.creation.box((150.0, 70.0, 110.0)),
    }


CATALOG = """\
# graspdb sample catalog (written by pipeline.samples.write_sample_catalog)
hand: paper
parts:
  - {id: mirror-shell, mesh: mirror-shell.stl, unit: mm, mass_kg: 1.2, friction: 2.86}
  - {id: l-bracket, mesh: l-bracket.stl, unit: mm, density_kg_m3: 7850, friction: 0.8}
  - {id: flanged-sleeve, mesh: flanged-sleeve.stl, unit: mm, mass_kg: 0.6, friction: 1.0}
  - {id: housing-box, mesh: housing-box.stl, unit: mm, mass_kg: 0.9, friction: 1.2}
  - {id: housing-box-scan, capture: housing-box-scan, mass_kg: 0.9, friction: 1.2}
"""

#: The scanned part: the housing box resting in the bucket, turned 0.1 rad about the vertical,
#: seen by the rig from three places around it (world from Σ_m of the true part).
SCAN_POSE = np.array(
    [[np.cos(0.1), -np.sin(0.1), 0, 0.01], [np.sin(0.1), np.cos(0.1), 0, -0.005], [0, 0, 1, 0.055], [0, 0, 0, 1.0]]
)


def write_sample_catalog(folder) -> Path:
    """Write the sample meshes and catalog.yaml into ``folder``; returns the catalog path.
    Existing files with the same content are left untouched (the inputs hash stays)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, mesh in sample_meshes().items():
        data = mesh.export(file_type="stl")
        p = folder / f"{name}.stl"
        if not p.exists() or p.read_bytes() != data:
            p.write_bytes(data)
    scan = folder / "housing-box-scan"
    if not (scan / "ground_truth.yaml").is_file():  # rendering is deterministic; done once
        from pipeline.stereo_render import render_capture

        box = sample_meshes()["housing-box"]
        box.apply_scale(1e-3)
        render_capture(box, SCAN_POSE, scan)
    cat = folder / "catalog.yaml"
    if not cat.exists() or cat.read_text() != CATALOG:
        cat.write_text(CATALOG)
    return cat
