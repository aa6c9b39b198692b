"""jaxgrasp.qp: the exact projection of (44) against brute force over every active set."""

from __future__ import annotations

import numpy as np
import pytest

from jaxgrasp.qp import project_bruteforce, project_polytope


def _polytope(rng, n=4, m=12):
    """A random bounded polytope around 0 (rows a·y <= b with b > 0), and a box."""
    A = rng.normal(size=(m, n))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = rng.uniform(0.2, 1.0, m)
    A = np.vstack([A, np.eye(n), -np.eye(n)])
    b = np.concatenate([b, np.full(2 * n, 2.0)])
    return A, b


@pytest.mark.parametrize("seed", range(40))
def test_projection_equals_bruteforce(seed):
    rng = np.random.default_rng(seed)
    A, b = _polytope(rng, m=int(rng.integers(4, 10)))
    v = rng.normal(size=4) * rng.choice([0.3, 1.0, 3.0])
    x0 = np.zeros(4)  # strictly feasible
    y = project_polytope(v, A, b, x0)
    ref = project_bruteforce(v, A, b)
    assert (A @ y - b).max() <= 1e-10
    assert np.abs(y - ref).max() <= 1e-9, (y, ref)


def test_projection_from_a_vertex_and_with_parallel_rows():
    # Parallel and duplicated rows (as two fingers' boxes give), start at a vertex of the box.
    A = np.vstack([np.eye(4), -np.eye(4), np.eye(4)[:2], 2 * np.eye(4)[:1]])
    b = np.concatenate([np.ones(4), np.ones(4), np.ones(2), [2.0]])
    x0 = np.array([1.0, 1.0, -1.0, 0.0])
    for v in (np.array([3.0, 0.5, -2.0, 0.2]), np.array([0.1, 0.2, 0.3, 0.4]), np.array([-5.0, 5.0, 5.0, -5.0])):
        y = project_polytope(v, A, b, x0)
        assert np.allclose(y, np.clip(v, -1, 1), atol=1e-12)


def test_infeasible_start_is_a_clear_error():
    A, b = np.eye(2), np.ones(2)
    with pytest.raises(ValueError, match="x0: infeasible"):
        project_polytope(np.zeros(2), A, b, x0=np.array([2.0, 0.0]))
