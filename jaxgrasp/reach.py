"""Reachable areas of the fingers and the object area (paper Sec. 3.2, eqs. 29-32, Figs. 9, 13).

For a contact with a fixed inward normal n and a fixed height p_y along Y_h, finger i can touch
the contact point at positions (X_h, Z_h) that form its *reachable area* (Theorem 1 and the
joint limits decide; Fig. 9 plots them). The paper approximates each area by a union of convex
polygons (29); for fingers 0 and 1 the prismatic joint q_i1 shifts the area (30); moving the
areas by the contact's offset from the centre of mass gives the object positions for which
finger i reaches (31), and the product of the four fingers' pieces gives the *object area*
(32): polytopes in x = (p_m,x, p_m,z, q11, q21).

How the areas are built here (the paper does not say): the exact IK
(:func:`jaxgrasp.kinematics.finger_ik`, every branch) is evaluated on a raster of contact
positions around the current contact (``step`` apart, q1 = 0), and the valid cells are covered by
axis-aligned rectangles at several widths (a column and its run of valid cells, two columns,
four, …, up to 32), overlapping. A rectangle spans cell centres only, so each of its corners
was checked valid; between raster points the IK is re-checked exactly wherever a grasp is
evaluated, so nothing invalid is ever returned (the synthesis backtracks instead).

Coordinates are Σ_h's (X_h, Z_h) in metres; the shift direction of finger i's area under q_i1
is its base z-axis (the q1 axis) projected on that plane.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp._jax import NO_YNN
from jaxgrasp._validate import as_float_array, check_index, check_normals
from jaxgrasp.hand import N_FINGERS, Hand
from jaxgrasp.kinematics import _finger, _ik

#: Widths (in raster columns) of the rectangles covering a reachable area.
WIDTHS = (1, 2, 4, 8, 16, 32)


class ReachArea(NamedTuple):
    """Finger i's reachable area at q_i1 = 0 as a union of rectangles in (X_h, Z_h) [m].

    boxes : (P, 4) float rows (x_lo, x_hi, z_lo, z_hi), P >= 0
    shift : (2,) float, the area at q_i1 is ``boxes + q_i1 * shift`` (0 for fingers 2, 3)
    grid  : (gx, gz, valid) the raster behind it: x (nx,), z (nz,), valid (nx, nz) bool
    """

    boxes: np.ndarray
    shift: np.ndarray
    grid: tuple


def _valid_raster(hand: Hand, i: int, X, Z, y_h, n_h):
    F = _finger(hand, i)
    R, o = hand.R_h_i0[i], hand.p_h_i0[i]
    P = jnp.stack(jnp.broadcast_arrays(X[:, None], y_h, Z[None, :]), axis=-1)  # (nx, nz, 3)
    p = (P - o) @ R
    n = n_h @ R
    return jnp.any(_ik(F, p, n, jnp.zeros((), P.dtype)).valid, axis=-1)


# The finger index is traced (the hand's arrays are indexed by it), so the four fingers share
# one program per raster shape.
_valid_raster_jit = jax.jit(_valid_raster, compiler_options=NO_YNN)


def _ik_raster(hand: Hand, i: int, X, Z, y_h, n_h):
    """The raster's IK per branch: joints (nx, nz, 4, 5) and validity (nx, nz, 4)."""
    F = _finger(hand, i)
    R, o = hand.R_h_i0[i], hand.p_h_i0[i]
    P = jnp.stack(jnp.broadcast_arrays(X[:, None], y_h, Z[None, :]), axis=-1)
    sol = _ik(F, (P - o) @ R, n_h @ R, jnp.zeros((), P.dtype))
    return sol.q, sol.valid


_ik_raster_jit = jax.jit(_ik_raster, compiler_options=NO_YNN)


def rectangles(valid: np.ndarray, widths=WIDTHS, min_cells: int = 1) -> np.ndarray:
    """Cover the True cells of ``valid`` (nx, nz) by rectangles of cell indices.

    For each width w, columns [k, k+w) (stride max(1, w/2)) are intersected and each run of
    at least ``min_cells`` cells becomes a rectangle (kx0, kx1, kz0, kz1), inclusive. Every
    cell of a rectangle is valid. Returns (P, 4) int, ordered by width, then k, then the run's
    start (the order of :func:`_rectangles_loop`, the reference: the synthesis breaks ties by
    index). All windows of one width at once: a window is valid where its column count of
    valid cells (a cumulative sum along x) is w.
    """
    valid = np.asarray(valid, bool)
    nx, nz = valid.shape
    cs = np.concatenate([np.zeros((1, nz), np.int32), np.cumsum(valid, axis=0, dtype=np.int32)])
    out = []
    for w in widths:
        if w > nx:
            break
        k = np.arange(0, nx - w + 1, max(1, w // 2))
        col = (cs[k + w] - cs[k]) == w  # (K, nz)
        d = np.diff(np.pad(col.astype(np.int8), ((0, 0), (1, 1))), axis=1)
        row, lo = np.nonzero(d == 1)  # row-major: by k, then by the run's start
        hi = np.nonzero(d == -1)[1] - 1
        keep = hi - lo + 1 >= min_cells
        kk = k[row[keep]]
        out.append(np.stack([kk, kk + w - 1, lo[keep], hi[keep]], axis=1))
    return np.concatenate(out).astype(np.int64).reshape(-1, 4) if out else np.zeros((0, 4), np.int64)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [a, b] (inclusive) of True in a 1-D mask."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def _rectangles_loop(valid: np.ndarray, widths=WIDTHS, min_cells: int = 1) -> np.ndarray:
    """:func:`rectangles` window by window (the reference it is tested against)."""
    nx = valid.shape[0]
    out = []
    for w in widths:
        if w > nx:
            break
        for k in range(0, nx - w + 1, max(1, w // 2)):
            col = np.all(valid[k : k + w], axis=0)
            for a, b in _runs(col):
                if b - a + 1 >= min_cells:
                    out.append((k, k + w - 1, a, b))
    return np.array(out, dtype=np.int64).reshape(-1, 4)


class RasterWindow(NamedTuple):
    """Where finger i's raster is evaluated around one contact (:func:`raster_window`).

    X (nx,), Z (nz,) : the cell centres in Σ_h [m] (nx, nz multiples of 32); y_h : the
    contact's height [m]; n_h (3,) its inward normal; shift (2,) as :class:`ReachArea`.
    """

    finger: int
    X: np.ndarray
    Z: np.ndarray
    y_h: float
    n_h: np.ndarray
    shift: np.ndarray


def raster_window(
    hand: Hand, i: int, contact_h, normal_h, half_width: float = 0.06, step: float = 0.001, q1: float = 0.0
) -> RasterWindow:
    """The raster of finger i's reachable area (29) around a contact: see :func:`finger_area`."""
    check_index("i", i, N_FINGERS)
    c = as_float_array("contact_h", contact_h, (3,), batch=False)
    n = as_float_array("normal_h", normal_h, (3,), batch=False)
    check_normals("normal_h", n)
    z_b = np.asarray(hand.R_h_i0)[i][:, 2]  # index on the host: eager indexing compiles
    q1_max = float(np.asarray(hand.q_upper)[i, 0])
    shift = np.array([z_b[0], z_b[2]]) if q1_max > 0 else np.zeros(2)
    anchor = c[[0, 2]] - q1 * shift  # the contact in the q1 = 0 area
    lo = c[[0, 2]] - half_width + np.minimum(0.0, -shift * q1_max)
    hi = c[[0, 2]] + half_width + np.maximum(0.0, -shift * q1_max)
    lo = anchor - np.ceil((anchor - lo) / step - 1e-9) * step
    nx = int(np.ceil((hi[0] - lo[0]) / step - 1e-9)) + 1
    nz = int(np.ceil((hi[1] - lo[1]) / step - 1e-9)) + 1
    # Bucket the raster shape (fewer compilations): round up to a multiple of 32 cells.
    nx, nz = -(-nx // 32) * 32, -(-nz // 32) * 32
    return RasterWindow(int(i), lo[0] + step * np.arange(nx), lo[1] + step * np.arange(nz), float(c[1]), n, shift)


def ik_valid(hand: Hand, w: RasterWindow) -> np.ndarray:
    """The window's IK mask (nx, nz) bool: some branch reaches the cell (q1 = 0)."""
    # host arrays into the jitted raster: no eager programs
    return np.asarray(_valid_raster_jit(hand, np.int32(w.finger), w.X, w.Z, np.float64(w.y_h), w.n_h))


def area_from_raster(w: RasterWindow, valid: np.ndarray) -> ReachArea:
    """The rectangles covering a window's valid cells (nx, nz) bool."""
    idx = rectangles(valid)
    X, Z = w.X, w.Z
    boxes = np.stack([X[idx[:, 0]], X[idx[:, 1]], Z[idx[:, 2]], Z[idx[:, 3]]], axis=1) if len(idx) else np.zeros((0, 4))
    return ReachArea(boxes, w.shift, (X, Z, valid))


def finger_area(
    hand: Hand,
    i: int,
    contact_h,
    normal_h,
    half_width: float = 0.06,
    step: float = 0.001,
    q1: float = 0.0,
    cell_clear=None,
    raster=None,
) -> ReachArea:
    """Finger i's reachable area (29) around a contact, for the contact's normal and height.

    contact_h : (3,) [m] and normal_h : (3,) (inward, unit) in Σ_h, the finger's q_i1 = ``q1``
    (fingers 0, 1). The raster covers ``half_width`` around the contact, widened for fingers
    0 and 1 by the q_i1 range toward -shift (the area at q_i1 > 0 is the q1 = 0 area shifted
    by q_i1 * shift). The raster passes through the contact itself, so a reachable contact
    always lies in some rectangle.

    cell_clear : optional ``f(cells_h (N, 3), q (N, 5)) -> (N,) bool``, called with the IK-valid
    (cell, branch) pairs (contact at the cell, q1 = 0): a branch it rejects (the finger would
    collide with the part placed at that cell) is invalid, so no rectangle covers a cell
    reachable only through a collision. (At q_i1 > 0 the links past the slide and the part
    move together by q_i1 along z_b, so the q1 = 0 check holds for the shifted area.)
    raster : optional ``f(X (nx,), Z (nz,), y_h, n_h) -> (nx, nz) bool``, the whole raster's
    validity at once in place of the IK mask and ``cell_clear`` (for example
    :func:`jaxgrasp.collision.raster_valid`, the same mask as ``cell_clear`` computed faster;
    the synthesis checks the rasters of all its starts at once, :func:`jaxgrasp.collision.rasters_valid`).
    """
    w = raster_window(hand, i, contact_h, normal_h, half_width, step, q1)
    X, Z = w.X, w.Z
    if raster is not None:
        valid = np.asarray(raster(X, Z, w.y_h, w.n_h), bool)
    elif cell_clear is None:
        valid = ik_valid(hand, w)
    else:
        q, ok = (np.asarray(a) for a in _ik_raster_jit(hand, np.int32(i), X, Z, np.float64(w.y_h), w.n_h))
        # branch by branch, only for the cells no earlier branch has cleared: a cell needs one
        valid = np.zeros(ok.shape[:2], bool)
        for br in range(ok.shape[2]):
            ix, iz = np.nonzero(ok[:, :, br] & ~valid)
            if len(ix):
                cells = np.stack([X[ix], np.full(len(ix), w.y_h), Z[iz]], axis=1)
                valid[ix, iz] = cell_clear(cells, q[ix, iz, br])
    return area_from_raster(w, valid)


def box_rows(box: np.ndarray, shift: np.ndarray, finger: int, offset_xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (31) for one rectangle: the object positions for which finger ``finger`` reaches.

    The contact sits at p_m,xz + offset_xz; the box (x_lo, x_hi, z_lo, z_hi) moves by
    q_i1·shift. Returns rows (4, 4) and rhs (4,) of A x <= b, x = (p_m,x, p_m,z, q11, q21).
    """
    A = np.zeros((4, 4))
    A[0, 0], A[1, 0], A[2, 1], A[3, 1] = 1.0, -1.0, 1.0, -1.0
    if finger < 2 and np.any(shift):
        # p_c - q_i1 * shift in the box: shift moves to the left-hand side.
        A[0, 2 + finger], A[1, 2 + finger] = -shift[0], shift[0]
        A[2, 2 + finger], A[3, 2 + finger] = -shift[1], shift[1]
    b = np.array([box[1] - offset_xz[0], -(box[0] - offset_xz[0]), box[3] - offset_xz[1], -(box[2] - offset_xz[1])])
    return A, b


def object_area(areas: list[ReachArea], offsets_xz: np.ndarray, choice, q_s_max) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (32) for one product set β: polytope A x <= b in x = (p_m,x, p_m,z, q11, q21).

    areas : the four :class:`ReachArea`; offsets_xz (4, 2) contact offsets from p_m in
    (X_h, Z_h); choice (4,) the rectangle index per finger; q_s_max (2,) upper limits of q11, q21.
    """
    rows, rhs = [], []
    for i in range(4):
        A, b = box_rows(areas[i].boxes[choice[i]], areas[i].shift, i, offsets_xz[i])
        rows.append(A)
        rhs.append(b)
    Aq = np.zeros((4, 4))
    Aq[0, 2], Aq[1, 2], Aq[2, 3], Aq[3, 3] = -1.0, 1.0, -1.0, 1.0
    rows.append(Aq)
    rhs.append(np.array([0.0, q_s_max[0], 0.0, q_s_max[1]]))
    return np.concatenate(rows), np.concatenate(rhs)


def containing(area: ReachArea, finger: int, x: np.ndarray, offset_xz: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Indices of finger ``finger``'s rectangles that contain its contact at x (4,)."""
    q1 = x[2 + finger] if finger < 2 else 0.0
    p = x[:2] + offset_xz - q1 * area.shift
    bx = area.boxes
    inside = (bx[:, 0] - tol <= p[0]) & (p[0] <= bx[:, 1] + tol) & (bx[:, 2] - tol <= p[1]) & (p[1] <= bx[:, 3] + tol)
    return np.flatnonzero(inside)


def ray_length(
    area: ReachArea, finger: int, idx: np.ndarray, x: np.ndarray, g: np.ndarray, offset_xz: np.ndarray
) -> np.ndarray:
    """How far (in units of g) x + t·g keeps finger ``finger``'s contact inside each box idx."""
    q1 = x[2 + finger] if finger < 2 else 0.0
    dq1 = g[2 + finger] if finger < 2 else 0.0
    p = x[:2] + offset_xz - q1 * area.shift
    d = g[:2] - dq1 * area.shift
    bx = area.boxes[idx]
    t = np.full(len(idx), np.inf)
    for k, (lo, hi) in enumerate(((0, 1), (2, 3))):
        dk = d[k]
        if dk > 0:
            t = np.minimum(t, (bx[:, hi] - p[k]) / dk)
        elif dk < 0:
            t = np.minimum(t, (bx[:, lo] - p[k]) / dk)
    return np.maximum(t, 0.0)
