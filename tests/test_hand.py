"""The hand model (jaxgrasp.hand): the bundled YAML against the paper's numbers, the pytree, load_hand errors."""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from jaxgrasp.hand import Hand, hand_from_dict, load_hand, paper_hand
from tests.conftest import examples_json_path

MM, DEG = 1e-3, math.pi / 180
T02, T13 = (0, 2), (1, 3)  # finger groups of the paper's "(i = 0, 2)" / "(i = 1, 3)"


@pytest.fixture(scope="module")
def sec21():
    return json.loads(examples_json_path().read_text())["hand_sec_2_1"]


@pytest.fixture(scope="module")
def paper_yaml() -> dict:
    res = importlib.resources.files("jaxgrasp").joinpath("data").joinpath("paper_hand.yaml")
    return yaml.safe_load(res.read_text(encoding="utf-8"))


def per_group(d, scale=1.0):
    """(4,) or (4, k) array from a paper {"fingers_0_2": v, "fingers_1_3": w} entry."""
    a, b = np.asarray(d["fingers_0_2"], float) * scale, np.asarray(d["fingers_1_3"], float) * scale
    return np.stack([a, b, a, b])


def test_paper_hand_loads_with_shapes():
    h = paper_hand()
    assert isinstance(h, Hand) and h.name == "paper-nakashima"
    shapes = {
        "z12": (4,), "q_lower": (4, 5), "q_upper": (4, 5), "tau_max": (4, 4), "theta_bar": (4,),
        "R_h_i0": (4, 3, 3), "p_h_i0": (4, 3), "link_mass": (4, 3), "link_com": (4, 3, 3), "l1": (),
    }  # fmt: skip
    for k, s in shapes.items():
        assert getattr(h, k).shape == s, k
        assert getattr(h, k).dtype == jnp.float64, k
    assert paper_hand() is h  # cached


def test_yaml_matches_paper_numbers(sec21):
    h = paper_hand()
    a = lambda x: np.asarray(x)
    np.testing.assert_allclose(a(h.l1), sec21["L1_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.l2_min), sec21["L2_min_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.l2_max), sec21["L2_max_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.z12), sec21["Z12_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.x34), sec21["X34_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.x45), sec21["X45_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.z45), sec21["Z45_mm"] * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.y34), per_group(sec21["Y34_mm"], MM), rtol=1e-15)
    np.testing.assert_allclose(a(h.y45), per_group(sec21["Y45_mm"], MM), rtol=1e-15)
    np.testing.assert_allclose(a(h.pad_sign), [-1, 1, -1, 1])  # Z5 of (2): minus for i = 0, 2
    # centres of mass (X, Y) of links 3, 4 and X of link 5 in their frames; masses
    np.testing.assert_allclose(a(h.link_com)[:, 0, :2], per_group(sec21["com_link3_mm"], MM), rtol=1e-15)
    np.testing.assert_allclose(a(h.link_com)[:, 1, :2], per_group(sec21["com_link4_mm"], MM), rtol=1e-15)
    np.testing.assert_allclose(a(h.link_com)[:, 2, 0], sec21["com_link5_X_mm"] * MM, rtol=1e-15)
    m = sec21["mass_links_kg"]
    np.testing.assert_allclose(a(h.link_mass), np.tile([m["m3"], m["m4"], m["m5"]], (4, 1)), rtol=1e-15)
    # joint limits
    lim, lo, hi = sec21["limits"], a(h.q_lower), a(h.q_upper)
    q1 = np.array(lim["q1_mm_fingers_0_1"]) * MM
    for i in range(4):
        np.testing.assert_allclose([lo[i, 0], hi[i, 0]], q1 if i in (0, 1) else [0, 0], atol=1e-15)
        grp = "fingers_0_2" if i in T02 else "fingers_1_3"
        np.testing.assert_allclose([lo[i, 1], hi[i, 1]], np.array(lim["q2_deg"][grp]) * DEG, rtol=1e-15)
        np.testing.assert_allclose([lo[i, 3], hi[i, 3]], np.array(lim["q4_deg"][grp]) * DEG, rtol=1e-15)
        np.testing.assert_allclose([lo[i, 4], hi[i, 4]], np.array(lim["q5_mm"]) * MM, rtol=1e-15)
    np.testing.assert_allclose(a(h.q34_max), lim["abs_q3_plus_q4_max_rad"], rtol=1e-15)
    # torque limits from motor torque x number of motors x reduction (inferred reading, ERRATA)
    tm = sec21["motor_max_torque_Nm"]["joints_1_to_4"]
    ratio = {k: int(v.split(":")[1].split()[0]) for k, v in sec21["gear_ratios"].items() if k != "joints_1_5"}
    np.testing.assert_allclose(
        a(h.tau_max)[:, :3], np.tile([tm * ratio["joint_2"], 2 * tm * ratio["joint_3"], tm * ratio["joint_4"]], (4, 1))
    )
    np.testing.assert_allclose(a(h.tau_max)[:, :3], np.tile([2.8, 11.2, 5.6], (4, 1)), rtol=1e-15)
    np.testing.assert_allclose(a(h.tau_max)[:, 3], 4 * sec21["motor_max_torque_Nm"]["joint_5"] / 0.010)


def test_inferred_values():
    h = paper_hand()
    np.testing.assert_allclose(np.asarray(h.theta_bar), 40 * DEG, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(h.q_lower)[:, 2], -120 * DEG, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(h.q_upper)[:, 2], 120 * DEG, rtol=1e-15)
    R = np.asarray(h.R_h_i0)
    np.testing.assert_allclose(np.einsum("fji,fjk->fik", R, R), np.tile(np.eye(3), (4, 1, 1)), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R[:, :, 1], np.tile([0, 1, 0], (4, 1)))  # y_b = +Y_h for every finger


def test_hand_is_a_pytree_with_static_name():
    h = paper_hand()
    leaves, treedef = jax.tree_util.tree_flatten(h)
    assert len(leaves) == len(dataclasses.fields(Hand)) - 1
    assert all(isinstance(x, jax.Array) for x in leaves)
    h2 = jax.tree_util.tree_unflatten(treedef, leaves)
    assert h2.name == h.name
    # traced through jit (name static), and vmappable over a stack of hands
    total = jax.jit(lambda hh: jnp.sum(hh.tau_max))(h)
    assert float(total) == pytest.approx(4 * (2.8 + 11.2 + 5.6 + 120.0))
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, 2 * x]), h)
    out = jax.vmap(lambda hh: hh.theta_bar[0])(stacked)
    np.testing.assert_allclose(np.asarray(out), [40 * DEG, 80 * DEG])
    with pytest.raises(dataclasses.FrozenInstanceError):
        h.name = "x"  # type: ignore[misc]


def test_load_hand_round_trip(tmp_path, paper_yaml):
    path = tmp_path / "hand.yaml"
    path.write_text(yaml.safe_dump(paper_yaml))
    h = load_hand(path)
    for a, b in zip(jax.tree_util.tree_leaves(h), jax.tree_util.tree_leaves(paper_hand())):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert h.name == paper_hand().name


def _set(d, path, value):
    d = copy.deepcopy(d)
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


_DELETE = object()


@pytest.mark.parametrize(
    "path, value, match",
    [
        (("fingers", 2, "theta_bar"), _DELETE, r"fingers\[2\]\.theta_bar: missing required field"),
        (("fingers", 1, "X99"), 0.1, r"fingers\[1\]\.X99: unknown field"),
        (("colour",), "red", r"colour: unknown field"),
        (("name",), _DELETE, r"name: missing required field"),
        (("fingers", 0, "Z12"), float("nan"), r"fingers\[0\]\.Z12: contains NaN or inf"),
        (
            ("fingers", 3, "tau_max"),
            [2.8, 11.2, float("inf"), 120.0],
            r"fingers\[3\]\.tau_max: contains NaN or inf \(first at index \[2\]: inf\)",
        ),
        (("fingers", 0, "q_lower"), [0.0, 0.0, 0.0, 0.0], r"fingers\[0\]\.q_lower: expected shape \(5,\), got \(4,\)"),
        (("fingers", 0, "base_origin"), "here", r"fingers\[0\]\.base_origin: expected a float array"),
        (
            ("fingers", 0, "base_rotation"),
            [[1, 0, 0], [0, 1, 0], [0, 0, -1]],
            r"fingers\[0\]\.base_rotation: must be a proper",
        ),
        (("fingers", 2, "pad_sign"), 0.5, r"fingers\[2\]\.pad_sign: must be -1 or \+1"),
        (("fingers", 1, "theta_bar"), 2.0, r"fingers\[1\]\.theta_bar: must be in \(0, pi/2\)"),
        (("fingers", 0, "q_upper"), [0.11, -1.0, 2.0, 2.4, 0.0], r"fingers\[0\]\.q_lower: q_lower\[1\] > q_upper\[1\]"),
        (("fingers", 0, "tau_max"), [2.8, 11.2, 5.6, 100.0], r"fingers\[0\]\.tau_max: .* disagrees with the drives"),
        (("fingers",), [], r"fingers: expected a list of 4"),
        (("layout", "L1"), -0.1, r"layout\.L1: must be > 0"),
        (("units",), "mm", r"units: only 'SI'"),
        (("drives", "pinion_radius_joint_5"), 0.0, r"drives\.pinion_radius_joint_5: must be > 0"),
    ],
)
def test_load_hand_errors_name_file_and_field(tmp_path, paper_yaml, path, value, match):
    f = tmp_path / "bad_hand.yaml"
    f.write_text(yaml.safe_dump(_set(paper_yaml, path, value)))
    with pytest.raises(ValueError, match=match) as exc:
        load_hand(f)
    assert str(exc.value).startswith(str(f) + ": ")


def test_load_hand_bad_files(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.yaml: hand file not found"):
        load_hand(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="cannot read hand file"):
        load_hand(tmp_path)  # a folder
    f = tmp_path / "broken.yaml"
    f.write_text("name: [unclosed\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: invalid YAML at line 2, column 1: expected ','"):
        load_hand(f)
    f.write_text("- just\n- a list\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: expected a mapping at the top level, got list"):
        load_hand(f)
    f.write_text("")
    with pytest.raises(ValueError, match=r"broken\.yaml: expected a mapping at the top level, got an empty file"):
        load_hand(f)
    f.write_bytes(b"name: \xff\n")
    with pytest.raises(ValueError, match=r"broken\.yaml: cannot read hand file \(not UTF-8 text"):
        load_hand(f)


def test_drives_block_is_optional(paper_yaml):
    h = hand_from_dict(_set(paper_yaml, ("drives",), _DELETE), "mem")
    np.testing.assert_array_equal(np.asarray(h.tau_max), np.asarray(paper_hand().tau_max))
