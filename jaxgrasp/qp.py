"""Exact Euclidean projection onto a small polytope (the projection step of problem (44)).

    proj(v) = argmin_y ½||y - v||²  s.t.  A y <= b,      y, v ∈ R^n (n = 4 here), A (m, n)

solved by the primal active-set method (Nocedal & Wright, Alg. 16.3) from a feasible point:
finite, and exact up to rounding, unlike a first-order method. Host-side numpy: the problems
are tiny (n = 4, m ~ 20) and come one per optimization start. :func:`project_bruteforce`
(every active set of size <= n) is the slow reference the tests compare against, and the
fallback when the active-set method stalls on a degenerate vertex (a zero step blocked by a
constraint dependent on the working set, where the plain method can cycle).
"""

from __future__ import annotations

import itertools

import numpy as np


def _extends(A: np.ndarray, keep: list[int], r: int, tol: float = 1e-10) -> bool:
    """Whether row r is independent of the linearly independent rows ``keep`` (one rank test)."""
    M = A[keep + [r]]
    return np.linalg.matrix_rank(M, tol=tol * max(1.0, np.abs(M).max())) == len(keep) + 1


def _independent(A: np.ndarray, rows: list[int], tol: float = 1e-10) -> list[int]:
    """A maximal linearly independent subset of ``rows`` (greedy, in order)."""
    keep: list[int] = []
    for r in rows:
        if len(keep) == A.shape[1]:  # full rank: no further row is independent
            break
        if _extends(A, keep, r, tol):
            keep.append(r)
    return keep


def project_polytope(v, A, b, x0, tol: float = 1e-12, max_iter: int = 200) -> np.ndarray:
    """Projection of v (n,) onto {y : A y <= b}, from a feasible x0 (A x0 <= b + tol).

    Raises ValueError when x0 is infeasible (the caller's iterate must be feasible).
    """
    v = np.asarray(v, float)
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    x = np.asarray(x0, float).copy()
    scale = 1.0 + np.abs(b).max(initial=0.0) + np.abs(x).max(initial=0.0)
    if (A @ x - b).max(initial=-np.inf) > 1e-9 * scale:
        raise ValueError(f"x0: infeasible start (violation {(A @ x - b).max():.3e})")
    W = _independent(A, [int(i) for i in np.flatnonzero(A @ x - b >= -1e-12 * scale)])
    n = x.size
    for _ in range(max_iter):
        g = x - v
        if W:
            AW = A[W]
            lam = np.linalg.solve(AW @ AW.T, -AW @ g)
            # n independent active rows pin x: the step is exactly zero (not rounding noise)
            p = np.zeros(n) if len(W) == n else -(g + AW.T @ lam)
        else:
            lam = np.zeros(0)
            p = -g
        if np.linalg.norm(p) <= tol * scale:
            if lam.size == 0 or lam.min() >= -tol * scale:
                return x
            W.pop(int(np.argmin(lam)))  # drop the constraint with the most negative multiplier
            continue
        Ap = A @ p
        slack = b - A @ x
        # Rows parallel to the working set have a·p ~ 0: a relative threshold keeps them out.
        cand = np.flatnonzero(
            (Ap > 1e-10 * np.linalg.norm(A, axis=1) * np.linalg.norm(p)) & ~np.isin(np.arange(len(b)), W)
        )
        alpha, block = 1.0, -1
        if cand.size:
            ratios = np.maximum(slack[cand], 0.0) / Ap[cand]
            k = int(np.argmin(ratios))
            if ratios[k] < 1.0:
                alpha, block = float(ratios[k]), int(cand[k])
        x = x + alpha * p
        if block >= 0:
            # W is independent, and so is every subset of it: the greedy over W + [block] would
            # keep W and decide on block alone, which is one rank test
            if len(W) < n and _extends(A, W, block):
                W.append(block)
            elif alpha <= tol:  # degenerate: no progress possible without a pivoting rule
                return _feasible_or_raise(project_bruteforce(v, A, b), A, b, scale)
    return _feasible_or_raise(project_bruteforce(v, A, b), A, b, scale)


def _feasible_or_raise(y, A, b, scale) -> np.ndarray:
    if (A @ y - b).max(initial=-np.inf) > 1e-9 * scale:  # pragma: no cover - the reference is exact
        raise RuntimeError("project_polytope: no feasible projection found")
    return y


def project_bruteforce(v, A, b) -> np.ndarray:
    """Reference: try every active set of size <= n, keep the nearest feasible KKT point."""
    v = np.asarray(v, float)
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    n = v.size
    best, best_d = None, np.inf
    for k in range(n + 1):
        for S in itertools.combinations(range(len(b)), k):
            S = list(S)
            if S:
                AS = A[S]
                if np.linalg.matrix_rank(AS) < k:
                    continue
                lam = np.linalg.solve(AS @ AS.T, AS @ v - b[S])
                y = v - AS.T @ lam
                if lam.min() < -1e-9:
                    continue
            else:
                y = v
            if (A @ y - b).max() <= 1e-9 and np.linalg.norm(y - v) < best_d:
                best, best_d = y, np.linalg.norm(y - v)
    if best is None:
        raise ValueError("empty polytope")
    return best
