"""Small dense linear algebra written out for one problem (vmap makes it vector code).

The engine solves thousands of tiny systems at once (7×7 normal equations, 6×12 and 3×9
factorizations, 3×3 eigenproblems). XLA:CPU runs ``jnp.linalg`` on a batch as one LAPACK
call per matrix, which for these sizes is slower than straight-line code, and LAPACK custom
calls after a ``while_loop`` or under ``pmap`` were seen to stall the XLA:CPU runtime. So
every routine here is written for one problem with Python-level loops over the (static)
dimensions, using only elementwise ops; vmap then turns every scalar op into a vector op.

* :func:`lu_solve`, :func:`solve`: Gaussian elimination with partial pivoting;
* :func:`cholesky_solve`: SPD systems (the IPM's normal equations);
* :func:`householder`, :func:`q_apply`, :func:`forward_sub`, :func:`least_norm`: QR of Aᵀ;
* :func:`householder_nullspace`, :func:`grasp_nullspace`: the elimination of the
  equilibrium A_e f = b_e (eq. 26) as f = f0 + N y.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxgrasp.equilibrium import skew


def lu_solve(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """Solve A X = B by Gaussian elimination with partial pivoting. A (n, n), B (n, k)."""
    n = A.shape[0]
    M = jnp.concatenate([A, B], axis=1)
    rows = jnp.arange(n)
    for k in range(n):
        col = jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0)
        p = jnp.argmax(col)
        rk, rp = M[k], M[p]
        M = M.at[k].set(rp)
        M = M.at[p].set(jnp.where(p == k, rp, rk))
        piv = M[k, k]
        piv = jnp.where(piv == 0, 1e-300, piv)
        f = jnp.where(rows > k, M[:, k] / piv, 0.0)
        M = M - f[:, None] * M[k][None, :]
    X = [None] * n
    for i in reversed(range(n)):
        t = M[i, n:]
        for j in range(i + 1, n):
            t = t - M[i, j] * X[j]
        d = M[i, i]
        X[i] = t / jnp.where(d == 0, 1e-300, d)
    return jnp.stack(X)


def solve(A: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve A x = b (A (n, n), b (n,)) with :func:`lu_solve`."""
    return lu_solve(A, b[:, None])[:, 0]


def sum_minor(x: jnp.ndarray) -> jnp.ndarray:
    """Sum over a short last axis as explicit adds: XLA:CPU reduces a minor axis of length
    3..12 of a batched array several times slower than it adds strided slices."""
    out = x[..., 0]
    for k in range(1, x.shape[-1]):
        out = out + x[..., k]
    return out


def cholesky_solve(H: jnp.ndarray, rhs_list: list[jnp.ndarray]) -> list[jnp.ndarray]:
    """Solve H x = r for each r in ``rhs_list``; H (n, n) SPD, unrolled Cholesky."""
    n = H.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(jnp.maximum(s, 1e-300))
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            t = H[i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv
    out = []
    for r in rhs_list:
        y = [None] * n
        for i in range(n):
            t = r[i]
            for k in range(i):
                t = t - L[i][k] * y[k]
            y[i] = t / L[i][i]
        x = [None] * n
        for i in reversed(range(n)):
            t = y[i]
            for k in range(i + 1, n):
                t = t - L[k][i] * x[k]
            x[i] = t / L[i][i]
        out.append(jnp.stack(x))
    return out


def householder(A_e: jnp.ndarray):
    """Householder QR of Aᵀ = Q R for A (n, m), n <= m (A_e (6, 12), or the (3, 9) of
    :func:`grasp_nullspace`), unrolled, Q kept as its n reflections.

    Returns vs (n unit vectors, lengths m … m−n+1), R (n, n) upper triangular, rank_ok (bool:
    every |R_kk| is above 1e-10 of A's largest entry; for A_e: the contacts span a full-rank
    grasp map). Column updates without ever forming Q: less memory traffic per batch element
    than updating (m, n)/(m, m) arrays in place.
    """
    X = A_e.T
    m, n = X.shape
    cols = [X[:, j] for j in range(n)]
    vs, diag = [], []
    scale = jnp.max(jnp.abs(X)) + 1e-300
    for k in range(n):
        x = cols[k][k:]
        alpha = -jnp.where(x[0] >= 0, 1.0, -1.0) * jnp.sqrt(sum_minor(x * x))
        v = x.at[0].add(-alpha)
        nv = jnp.sqrt(sum_minor(v * v))
        v = v / jnp.where(nv > 0, nv, 1.0)
        for j in range(k, n):
            cj = cols[j]
            cols[j] = jnp.concatenate([cj[:k], cj[k:] - 2.0 * v * sum_minor(v * cj[k:])])
        vs.append(v)
        diag.append(alpha)
    rank_ok = jnp.min(jnp.abs(jnp.stack(diag))) > 1e-10 * scale
    return vs, jnp.stack(cols, axis=1)[:n], rank_ok


def q_apply(vs, Y: jnp.ndarray) -> jnp.ndarray:
    """Q Y = H_0 H_1 … H_{n−1} Y for Y (m, c), the reflections vs of :func:`householder`."""
    for k in reversed(range(len(vs))):
        v, Yk = vs[k], Y[k:]
        Y = jnp.concatenate([Y[:k], Yk - 2.0 * v[:, None] * sum_minor((v[:, None] * Yk).T)[None, :]], 0)
    return Y


def forward_sub(R, rank_ok, b):
    """u = R^{-T} b (n,) by forward substitution, R (n, n) upper triangular, b (n,). Where
    rank_ok is False the diagonal is replaced by 1 (u is then finite but meaningless)."""
    n = R.shape[0]
    u = []
    for i in range(n):
        t = b[i]
        for k in range(i):
            t = t - R[k, i] * u[k]
        u.append(t / jnp.where(rank_ok, R[i, i], 1.0))
    return jnp.stack(u)


def least_norm(vs, R, rank_ok, b):
    """Least-norm f (m,) with A f = b (n,), from A = Rᵀ Q1ᵀ: f = Q1 R^{-T} b = Q [u; 0]."""
    u = forward_sub(R, rank_ok, b)
    pad = jnp.zeros((vs[0].shape[0] - u.shape[0],), u.dtype)
    return q_apply(vs, jnp.concatenate([u, pad])[:, None])[:, 0]


def householder_nullspace(A_e: jnp.ndarray, b_e: jnp.ndarray, qr=None):
    """Orthonormal null space N (12, 6) and least-norm solution f0 (12,) of A_e f = b_e, for
    A_e (6, 12), b_e (6,); and rank_ok (see :func:`householder`). Every solution is f0 + N y.

    qr : the factors of :func:`householder` when the caller already has them."""
    vs, R, rank_ok = householder(A_e) if qr is None else qr
    m, n = A_e.shape[1], R.shape[0]
    u = forward_sub(R, rank_ok, b_e)
    # One pass of the reflections over [u; 0 | I[:, n:]] gives f0 and N together.
    Y = jnp.concatenate(
        [jnp.concatenate([u, jnp.zeros((m - n,), u.dtype)])[:, None], jnp.eye(m, dtype=u.dtype)[:, n:]], 1
    )
    Y = q_apply(vs, Y)
    return Y[:, 1:], Y[:, 0], rank_ok


#: Orthonormal basis (4, 3) of the vectors of R^4 whose entries sum to 0 (Helmert's).
_H4 = np.array([[1, 1, 1], [-1, 1, 1], [0, -2, 1], [0, 0, -3]]) / np.sqrt([2.0, 6.0, 12.0])


def is_grasp_map(A_e: jnp.ndarray) -> jnp.ndarray:
    """True when A_e (6, 12) is [G(p_0) … G(p_3)], G(p) = [I; S(p)] (eq. 26's form)."""
    top = A_e[:3].reshape(3, 4, 3)
    S = A_e[3:].reshape(3, 4, 3).transpose(1, 0, 2)  # (4, 3, 3) the blocks S(p_i)
    eye = jnp.eye(3, dtype=A_e.dtype)
    return jnp.all(top == eye[:, None, :]) & jnp.all(S == -jnp.swapaxes(S, 1, 2))


def grasp_nullspace(A_e: jnp.ndarray, b_e: jnp.ndarray):
    """:func:`householder_nullspace` for A_e = [G(p_0) … G(p_3)] (see :func:`is_grasp_map`),
    by a 3×9 factorization instead of the 6×12 one (cheaper).

    Write f_i = a/2 + Σ_j H4[i, j] g_j (a ∈ R³, g = (g_0, g_1, g_2) ∈ R⁹, H4 orthonormal with
    columns summing to 0), an orthogonal change of variables. The force rows give Σ_i f_i =
    2a = b_F; the moment rows give C g = b_M − S(P) a with q_j = Σ_i H4[i, j] p_i,
    C = [S(q_0) S(q_1) S(q_2)] (3, 9) and P = Σ_i p_i / 2. So the null space is g ∈ null(C)
    (a = 0), orthonormal through H4, and the least-norm solution has the least-norm g.
    Returns N (12, 6), f0 (12,), rank_ok like :func:`householder_nullspace`.
    """
    dt = A_e.dtype
    S = A_e[3:].reshape(3, 4, 3).transpose(1, 0, 2)  # (4, 3, 3)
    p = jnp.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=-1)  # (4, 3)
    H4 = jnp.asarray(_H4, dt)
    q = [sum(H4[i, j] * p[i] for i in range(4)) for j in range(3)]
    C = jnp.concatenate([skew(qj) for qj in q], axis=1)  # (3, 9)
    vs, R, _ = householder(C)
    # The rank test on the scale of the general factorization (entries of A_e, >= 1).
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(p)))
    rank_ok = jnp.min(jnp.abs(jnp.diagonal(R))) > 1e-10 * scale
    a = 0.5 * b_e[:3]
    P = 0.5 * (p[0] + p[1] + p[2] + p[3])
    u = forward_sub(R, rank_ok, b_e[3:] - jnp.cross(P, a))
    Y = jnp.concatenate([jnp.concatenate([u, jnp.zeros((6,), dt)])[:, None], jnp.eye(9, dtype=dt)[:, 3:]], 1)
    Y = q_apply(vs, Y).reshape(3, 3, 7)  # (j, k, ·): g_j's component k
    fN = [sum(H4[i, j] * Y[j] for j in range(3)) for i in range(4)]  # (3, 7) per finger
    F = jnp.concatenate(fN, axis=0)  # (12, 7)
    f0 = F[:, 0] + jnp.tile(0.5 * a, 4)
    return F[:, 1:], f0, rank_ok
