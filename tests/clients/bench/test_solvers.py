"""The solver benchmark's pieces on a few generated problems (the full suite is `tandem bench solvers`)."""

import numpy as np
import pytest

from clients.bench.solvers import (
    bench_backend,
    default_path_times,
    generated_calls,
    generated_problems,
    shifted_geometric_mean,
)


def test_generated_problems_have_the_shapes_of_n_arms():
    for n in (2, 4, 8):
        problems = generated_problems(n, 3, seed=1)
        assert len(problems) == 3
        assert problems[0].W.shape == (6, 6 * n) and problems[0].A_int.shape == (4 * (n - 1), 6 * n)


def test_bench_backend_reports_times_failures_and_residuals():
    problems = generated_problems(2, 5, seed=2)
    stats = bench_backend("proxsuite", problems)
    assert stats["problems"] == 5 and stats["failures"] == 0
    assert 0 < stats["median_us"] <= stats["p99_us"] <= stats["max_us"]
    assert stats["update_solve_median_us"] >= stats["median_us"]
    assert stats["primal_residual_max"] < 1e-5
    default = default_path_times(generated_calls(2, 5, seed=2))
    assert 0 < default["median_us"] <= default["p99_us"] and 0.0 <= default["fast_share"] <= 1.0


def test_shifted_geometric_mean():
    assert shifted_geometric_mean(np.array([10.0, 10.0])) == pytest.approx(10.0)
    assert shifted_geometric_mean(np.array([0.0, 30.0])) == pytest.approx(np.sqrt(10.0 * 40.0) - 10.0)
