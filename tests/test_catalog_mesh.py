"""pipeline.catalog and pipeline.mesh: validation with named errors, Σ_m, mass, samples, stable poses.

References are independent of the code under test: a box's analytic volume, faces and
resting heights.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.catalog import CatalogError, load_catalog
from pipeline.mesh import MeshError, load_mesh_part, stable_poses

BOX = (100.0, 60.0, 80.0)  # mm


@pytest.fixture()
def files(tmp_path):
    m = trimesh.creation.box(BOX)
    m.apply_translation([30.0, -5.0, 12.0])  # the file's origin is not the centre of mass
    m.export(tmp_path / "box.stl")
    (tmp_path / "notamesh.stl").write_text("hello, I am not a mesh\n")
    (tmp_path / "cap").mkdir()
    return tmp_path


def _write(tmp_path, text):
    p = tmp_path / "catalog.yaml"
    p.write_text(text)
    return p


def test_valid_catalog(files):
    cat = load_catalog(_write(files, "hand: paper\nparts:\n  - {id: box-part, mesh: box.stl, unit: mm, density_kg_m3: 2700, friction: 0.8}\n"
                                     "  - {id: cap-part, capture: cap, mass_kg: 0.5, friction: 1.2}\n"))  # fmt: skip
    assert cat.errors == ()
    a, b = cat.parts
    assert (a.id, a.source, a.unit, a.scale, a.density_kg_m3, a.mass_kg) == (
        "box-part",
        "mesh",
        "mm",
        1e-3,
        2700.0,
        None,
    )
    assert a.path == (files / "box.stl").resolve()
    assert (b.source, b.mass_kg, b.unit) == ("capture", 0.5, "m")


@pytest.mark.parametrize(
    "entry, match",
    [
        (
            "{id: p1, mesh: box.stl, friction: 0.8, density_kg_m3: 1000, colour: red}",
            "parts\\[0\\] \\(p1\\): unknown key\\(s\\) colour",
        ),
        ("{id: p1, mesh: box.stl, density_kg_m3: 1000}", "parts\\[0\\] \\(p1\\): friction: missing"),
        ("{id: p1, mesh: box.stl, friction: 0.8, mass_kg: -2}", "p1\\): mass_kg: must be a number > 0"),
        ("{id: p1, mesh: nothere.stl, friction: 0.8, mass_kg: 1}", "p1\\): mesh: file not found"),
        ("{id: P_1, mesh: box.stl, friction: 0.8, mass_kg: 1}", "id: must match"),
        ("{id: p1, mesh: box.stl, capture: cap, friction: 0.8, mass_kg: 1}", "exactly one of mesh \\| capture"),
        ("{id: p1, capture: cap, friction: 0.8}", "p1\\): mass_kg: missing"),
        ("{id: p1, mesh: box.stl, friction: 0.8}", "mass_kg or density_kg_m3: missing"),
        ("{id: p1, mesh: box.stl, friction: 0.8, mass_kg: 1, unit: inch}", "unit: expected m or mm"),
    ],
)
def test_bad_part_is_reported_and_the_rest_kept(files, entry, match):
    cat = load_catalog(
        _write(files, f"parts:\n  - {entry}\n  - {{id: good, mesh: box.stl, unit: mm, mass_kg: 1.0, friction: 1.0}}\n")
    )
    assert [p.id for p in cat.parts] == ["good"]
    ((label, msg),) = cat.errors
    assert "catalog.yaml" in msg
    import re

    assert re.search(match, msg), msg


def test_duplicate_ids(files):
    cat = load_catalog(
        _write(
            files,
            "parts:\n  - {id: a, mesh: box.stl, mass_kg: 1, friction: 1}\n  - {id: a, mesh: box.stl, mass_kg: 1, friction: 1}\n",
        )
    )
    assert [p.id for p in cat.parts] == ["a"] and "duplicate part id" in cat.errors[0][1]


@pytest.mark.parametrize(
    "text, match",
    [("parts: [\n", "invalid YAML at line 2"), ("- 1\n- 2\n", "expected a mapping"), ("parts: []\n", "non-empty list"),
     ("hand: paper\nparts:\n  - {id: a, mesh: box.stl, mass_kg: 1, friction: 1}\nextra: 1\n", "unknown key\\(s\\) extra"),
     ("hand: nohand.yaml\nparts:\n  - {id: a, mesh: box.stl, mass_kg: 1, friction: 1}\n", "hand: file not found")],
)  # fmt: skip
def test_unusable_catalog_file(files, text, match):
    with pytest.raises(CatalogError, match=match):
        load_catalog(_write(files, text))
    with pytest.raises(CatalogError, match="catalog file not found"):
        load_catalog(files / "missing.yaml")


def test_box_mesh_frame_mass_and_samples(files):
    part = load_mesh_part("box-part", files / "box.stl", scale=1e-3, density_kg_m3=2700.0, n_points=3000)
    a = np.array(BOX) * 1e-3
    assert np.allclose(part.com_in_file, np.array([30.0, -5.0, 12.0]) * 1e-3, atol=1e-12)
    assert np.allclose(part.mesh.vertices.mean(axis=0), 0.0, atol=1e-12)  # Σ_m origin at the centre of mass
    assert part.mass_kg == pytest.approx(2700.0 * np.prod(a), rel=1e-9)
    # Every sample lies on a face of the box and its normal points into the box, along that face's axis.
    P, N = part.points, part.normals
    k = np.argmax(np.abs(N), axis=1)  # the face's axis
    r = np.arange(len(N))
    assert np.allclose(np.abs(N[r, k]), 1.0, atol=1e-9)
    assert np.allclose(np.abs(P[r, k]), a[k] / 2, atol=1e-9)  # on that face
    assert np.all(N[r, k] * P[r, k] < 0)  # pointing into the box
    assert np.all(np.abs(P) <= a / 2 + 1e-9)
    # Area weighting: the share of samples per face pair matches the face areas.
    areas = np.array([a[1] * a[2], a[0] * a[2], a[0] * a[1]])
    share = np.bincount(k, minlength=3) / len(k)
    assert np.allclose(share, areas / areas.sum(), atol=0.03)


def test_box_stable_poses_rest_on_a_face(files):
    part = load_mesh_part("box-part", files / "box.stl", scale=1e-3, mass_kg=1.0)
    poses = stable_poses(part, max_poses=6)
    assert len(poses) == 6
    probs = [p for _, p in poses]
    assert probs == sorted(probs, reverse=True) and sum(probs) <= 1 + 1e-9
    a = np.array(BOX) * 1e-3
    for R, _ in poses:
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        z = (part.mesh.vertices @ R.T)[:, 2]
        assert np.sum(np.isclose(z, z.min(), atol=1e-9)) >= 4  # a whole face on the floor
    # The likeliest pose lies on a largest face (100 x 80 mm): it stands 60 mm tall.
    z = (part.mesh.vertices @ poses[0][0].T)[:, 2]
    assert z.max() - z.min() == pytest.approx(a[1], abs=1e-9)


def test_bad_meshes_are_named_errors(files):
    with pytest.raises(MeshError, match="box-part: .*notamesh.stl: (not a readable mesh|empty mesh)"):
        load_mesh_part("box-part", files / "notamesh.stl", mass_kg=1.0)
    with pytest.raises(MeshError, match="file not found"):
        load_mesh_part("box-part", files / "gone.stl", mass_kg=1.0)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 1]], float)
    trimesh.Trimesh(v, [[0, 1, 2], [0, 1, 3], [1, 2, 3], [0, 2, 3]], process=False).export(files / "nan.ply")
    with pytest.raises(MeshError, match="NaN"):
        load_mesh_part("nan-part", files / "nan.ply", mass_kg=1.0)
    c = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    trimesh.Trimesh(c.vertices, c.faces[np.abs(c.face_normals[:, 2]) < 0.5]).export(
        files / "open.stl"
    )  # a tube, no caps: an open surface is used (issue 15), its centre of mass from the hull
    tube = load_mesh_part("open-part", files / "open.stl", mass_kg=1.0, n_points=500)
    assert tube.open_surface and "open surface" in tube.repaired[-1]
    np.testing.assert_allclose(tube.com_in_file, c.convex_hull.center_mass, atol=1e-12)
    r_xy = tube.points[:, :2]
    assert np.all(np.einsum("ij,ij->i", tube.normals[:, :2], r_xy) < 0)  # inward: toward the axis
    assert np.abs(tube.normals[:, 2]).max() < 0.5
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]]).export(files / "flat.stl")
    with pytest.raises(MeshError, match="flat-part: .*flat.stl: degenerate"):
        load_mesh_part("flat-part", files / "flat.stl", mass_kg=1.0)
    with pytest.raises(MeshError, match="com_m: .* outside the part's convex hull"):
        load_mesh_part("open-part", files / "open.stl", mass_kg=1.0, com_m=(0.0, 0.0, 0.2))
