"""Small dense solves written out for one problem (vmap makes them vector code).

XLA:CPU runs ``jnp.linalg.solve`` on a batch as one LAPACK call per matrix; for 7×7 systems
that is slower than straight-line code, and LAPACK calls after a ``while_loop`` were seen to
stall the XLA:CPU runtime on this machine. These helpers use only elementwise ops.
"""

from __future__ import annotations

import jax.numpy as jnp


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
