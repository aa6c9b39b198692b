"""jaxgrasp.reach: the reachable areas (29)-(30) and the object area (31)-(32).

Checks: every rectangle lies on valid raster cells and its corners pass the exact IK; the
rectangles cover every valid raster cell; the q_i1 shift of (30) is the finger's translation;
and a point of an object-area polytope puts every finger's contact in its rectangle.
"""

from __future__ import annotations

import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp import reach
from jaxgrasp.kinematics import finger_ik_hand
from pipeline.examples import example3_contacts_m, example_contacts_in_hand, example_p_m

HAND = jg.paper_hand()


@pytest.fixture(scope="module")
def example3():
    c_m, n_m = example3_contacts_m()
    p_m = example_p_m("example_3_initial")
    ch, nh = example_contacts_in_hand(c_m, n_m, p_m)
    areas = [reach.finger_area(HAND, i, ch[i], nh[i]) for i in range(4)]
    return ch, nh, p_m, areas


def test_rectangles_cover_exactly_the_valid_cells():
    rng = np.random.default_rng(0)
    valid = rng.random((40, 30)) < 0.6
    valid[5:25, 3:20] = True
    rect = reach.rectangles(valid)
    covered = np.zeros_like(valid)
    for x0, x1, z0, z1 in rect:
        assert valid[x0 : x1 + 1, z0 : z1 + 1].all()  # only valid cells
        covered[x0 : x1 + 1, z0 : z1 + 1] = True
    assert np.array_equal(covered, valid)  # width-1 columns cover every valid cell


def test_rectangles_match_the_window_by_window_loop(example3):
    """The vectorized cover (all windows of a width at once) is the loop's, rectangle for
    rectangle and in its order (the synthesis breaks ties by index): on real rasters (Example
    3's four areas), random masks of several densities, and the edge cases."""
    rng = np.random.default_rng(2)
    masks = [a.grid[2] for a in example3[3]]
    masks += [rng.random((64, 96)) < p for p in (0.05, 0.5, 0.95)]
    masks += [np.zeros((32, 32), bool), np.ones((32, 64), bool), np.ones((1, 5), bool), np.ones((3, 1), bool)]
    for m in masks:
        for min_cells in (1, 3):
            got, ref = reach.rectangles(m, min_cells=min_cells), reach._rectangles_loop(m, min_cells=min_cells)
            assert got.dtype == ref.dtype and got.shape == ref.shape
            np.testing.assert_array_equal(got, ref)
    assert sum(len(reach.rectangles(m)) for m in masks[:4]) > 1000  # the real areas have many


def test_area_corners_pass_the_exact_ik(example3):
    ch, nh, _, areas = example3
    rng = np.random.default_rng(1)
    for i, a in enumerate(areas):
        assert len(a.boxes) > 0
        pick = a.boxes[rng.choice(len(a.boxes), size=min(40, len(a.boxes)), replace=False)]
        corners = np.concatenate([pick[:, [0, 2]], pick[:, [0, 3]], pick[:, [1, 2]], pick[:, [1, 3]]])
        p = np.stack([corners[:, 0], np.full(len(corners), ch[i, 1]), corners[:, 1]], axis=1)
        sol = finger_ik_hand(HAND, i, p, np.broadcast_to(nh[i], p.shape), 0.0)
        assert np.asarray(sol.valid).any(axis=-1).all(), f"finger {i}: a rectangle corner is not reachable"


def test_contact_is_inside_its_area(example3):
    ch, _, p_m, areas = example3
    x = np.array([p_m[0], p_m[2], 0.0, 0.0])
    for i in range(4):
        off = ch[i, [0, 2]] - p_m[[0, 2]]
        assert reach.containing(areas[i], i, x, off).size > 0


def test_prismatic_shift_is_the_finger_translation(example3):
    """(30): contact p reachable at q_i1 = q <=> p - q·shift reachable at q_i1 = 0."""
    ch, nh, _, areas = example3
    for i in (0, 1):
        a = areas[i]
        assert np.allclose(a.shift, np.asarray(HAND.R_h_i0[i])[[0, 2], 2])
        for q in (0.01, 0.03):
            p = ch[i] + q * np.array([a.shift[0], 0.0, a.shift[1]])
            v_q = np.asarray(finger_ik_hand(HAND, i, p, nh[i], q).valid).any()
            v_0 = np.asarray(finger_ik_hand(HAND, i, ch[i], nh[i], 0.0).valid).any()
            assert v_q == v_0


def test_object_area_polytope_is_the_product_of_boxes(example3):
    """(31)-(32): y is in the polytope of a box choice <=> every finger's contact at y is in
    its chosen box and q_s is within its limits."""
    ch, _, p_m, areas = example3
    off = ch[:, [0, 2]] - p_m[[0, 2]]
    q_hi = np.asarray(HAND.q_upper)[:2, 0]
    rng = np.random.default_rng(2)
    lo = np.array([p_m[0] - 0.02, p_m[2] - 0.02, 0.0, 0.0])
    hi = np.array([p_m[0] + 0.02, p_m[2] + 0.02, 0.05, 0.05])
    hits = 0
    for y in rng.uniform(lo, hi, size=(4000, 4)):
        inside = [reach.containing(areas[i], i, y, off[i]) for i in range(4)]
        if not all(len(c) for c in inside):
            continue
        choice = [int(rng.choice(c)) for c in inside]
        A, b = reach.object_area(areas, off, choice, q_hi)
        assert (A @ y - b).max() <= 1e-12  # y itself
        hits += 1
        for y2 in y + rng.normal(scale=0.003, size=(20, 4)):
            in_poly = (A @ y2 - b).max() <= 0
            in_boxes = all(choice[i] in reach.containing(areas[i], i, y2, off[i], tol=0.0) for i in range(4))
            in_boxes = in_boxes and bool(np.all(y2[2:] >= 0) and np.all(y2[2:] <= q_hi))
            assert in_poly == in_boxes
    assert hits > 10


@pytest.mark.parametrize(
    "args, match",
    [
        ((4, [0.0, 0.3, 0.0], [1.0, 0.0, 0.0]), "i: finger index"),
        ((0, [np.nan, 0.3, 0.0], [1.0, 0.0, 0.0]), r"contact_h: contains NaN or inf \(first at index \[0\]"),
        ((0, [0.0, 0.3], [1.0, 0.0, 0.0]), r"contact_h: expected shape \(3,\), got \(2,\)"),
        ((0, [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]), "normal_h: zero-length normal"),
    ],
)
def test_finger_area_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        reach.finger_area(HAND, *args)
