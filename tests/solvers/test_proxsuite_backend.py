"""ProxSuite's warm start on a short budget, and the cold retry when it does not converge in it."""

import numpy as np

from solvers.backends import ProxSuiteBackend
from solvers.problem import QPProblem


def _box_problem(target: np.ndarray, low: float, high: float) -> QPProblem:
    """min |x - target|^2 with low <= x <= high, and x_0 + x_1 = 1."""
    n = target.size
    return QPProblem(H=np.eye(n), g=-target, A=np.r_[[[1.0, 1.0] + [0.0] * (n - 2)]], b=np.array([1.0]),
                     C=np.eye(n), lower=np.full(n, low), u=np.full(n, high))


def _reference(problem: QPProblem) -> np.ndarray:
    return ProxSuiteBackend().solve(problem).x  # a fresh backend: a cold start with the whole budget


def test_a_stalled_warm_start_is_retried_cold_and_solves():
    backend = ProxSuiteBackend(warm_max_iter=1)  # so short that a new active set cannot be reached warm
    first = _box_problem(np.array([3.0, -2.0, 0.5, 4.0, -1.0, 2.0]), -0.5, 0.5)
    assert backend.solve(first).status == "solved"
    second = _box_problem(np.array([-3.0, 2.0, -0.5, -4.0, 1.0, -2.0]), -1.0, 1.0)  # every bound flips
    solution = backend.solve(second)
    assert solution.status == "solved"
    assert solution.extra["cold_retry"]
    np.testing.assert_allclose(solution.x, _reference(second), atol=1e-6)


def test_a_warm_start_near_the_last_answer_needs_no_retry():
    backend = ProxSuiteBackend()
    target = np.array([3.0, -2.0, 0.5, 4.0, -1.0, 2.0])
    backend.solve(_box_problem(target, -0.5, 0.5))
    solution = backend.solve(_box_problem(target + 1e-4, -0.5, 0.5))
    assert solution.status == "solved" and not solution.extra["cold_retry"]
    np.testing.assert_allclose(solution.x, _reference(_box_problem(target + 1e-4, -0.5, 0.5)), atol=1e-6)
