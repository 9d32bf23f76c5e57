"""Stability of the target impedance: the conditions against roots, the exact-delay boundary against a
time-domain simulation, the sampled loop against its own recursion, and the parameter choice."""

import numpy as np
import pytest

from service.stability import (
    characteristic_cubic,
    choose_parameters,
    discrete_matrix,
    discrete_stable,
    omega_max,
    omega_max_discrete,
    omega_max_exact_delay,
    omega_max_paper,
    omega_max_routh_hurwitz,
    paper_stable,
    routh_hurwitz_stable,
)


def _cubic_stable_by_roots(omega, xi, T):
    return bool(np.all(np.roots(characteristic_cubic(omega, xi, T)).real < 0))


@pytest.mark.parametrize("T", [0.001, 0.002, 0.005, 0.008])
def test_routh_hurwitz_matches_the_roots_on_a_grid(T):
    mismatches = 0
    for xi in np.linspace(0.05, 3.0, 40):
        for omega in np.linspace(1.0, 1.2 / T, 60):
            if abs(omega - omega_max_routh_hurwitz(xi, T)) < 1e-6 / T:
                continue
            mismatches += routh_hurwitz_stable(omega, xi, T) != _cubic_stable_by_roots(omega, xi, T)
    assert mismatches == 0


def test_paper_eq13_admits_unstable_points_that_routh_hurwitz_refuses():
    T, xi = 0.001, 1.0
    omega = 0.5 * (omega_max_routh_hurwitz(xi, T) + omega_max_paper(xi, T))
    assert paper_stable(omega, xi, T)
    assert not _cubic_stable_by_roots(omega, xi, T)
    assert not routh_hurwitz_stable(omega, xi, T)
    # and the bound where they agree: the paper's region contains the true one for every xi
    for xi in np.linspace(0.05, 3.0, 50):
        assert omega_max_paper(xi, T) >= omega_max_routh_hurwitz(xi, T) - 1e-9


def _simulate_delayed(omega, xi, T, seconds=2.0, substeps=50):
    """r'' = -(2 xi w r'(t - 2T) + w^2 r(t - 2T)), fine explicit steps; returns the late amplitude / the early."""
    dt = T / substeps
    lag = 2 * substeps
    n = int(seconds / dt)
    r, v = np.zeros(n), np.zeros(n)
    r[: lag + 1] = 1e-3
    for k in range(lag, n - 1):
        a = -(2 * xi * omega * v[k - lag] + omega**2 * r[k - lag])
        v[k + 1] = v[k] + dt * a
        r[k + 1] = r[k] + dt * v[k + 1]
    early = np.max(np.abs(r[: n // 4]))
    late = np.max(np.abs(r[-n // 4 :]))
    return late / early


@pytest.mark.parametrize("xi", [0.3, 1.0, 2.0])
def test_exact_delay_boundary_matches_a_time_domain_simulation(xi):
    T = 0.005
    w = omega_max_exact_delay(xi, T)
    assert _simulate_delayed(0.95 * w, xi, T) < 0.5
    assert _simulate_delayed(1.05 * w, xi, T) > 2.0


def test_sampled_loop_boundary_matches_its_recursion():
    T, xi = 0.002, 1.0
    w = omega_max_discrete(xi, T, delay_steps=2)
    for factor, grows in ((0.97, False), (1.03, True)):
        a = discrete_matrix(factor * w, xi, T, 2)
        x = np.zeros(a.shape[0])
        x[0] = 1e-3
        for _ in range(20000):
            x = a @ x
        assert (np.abs(x[0]) > 1e-3) == grows
    assert discrete_stable(0.97 * w, xi, T, 2) and not discrete_stable(1.03 * w, xi, T, 2)


def test_methods_are_ordered_and_shorter_periods_help():
    for T in (0.001, 0.002, 0.005, 0.008):
        b = omega_max(1.0, T, delay_steps=2)  # the paper's 2T delay in the sampled model too
        assert b["paper"] > b["routh_hurwitz"] > b["exact_delay"] > b["discrete"] > 0
    assert omega_max(1.0, 0.001)["exact_delay"] == pytest.approx(2 * omega_max(1.0, 0.002)["exact_delay"], rel=1e-6)


def test_choice_lands_inside_the_region_with_its_margin():
    for T in (0.001, 0.005):
        chosen = choose_parameters(mass=10.0, T=T, xi=1.0, margin=0.5)
        assert chosen["omega_n"] == pytest.approx(0.5 * omega_max(1.0, T)["discrete"])  # the loop's own delay
        assert discrete_stable(chosen["omega_n"], 1.0, T) and not discrete_stable(2.05 * chosen["omega_n"], 1.0, T)
        assert chosen["K"] == pytest.approx(chosen["omega_n"] ** 2 * 10.0)
        assert chosen["B"] == pytest.approx(2.0 * chosen["omega_n"] * 10.0)
    with pytest.raises(ValueError, match="margin"):
        choose_parameters(10.0, 0.001, margin=1.5)


@pytest.mark.slow
@pytest.mark.parametrize("T", [0.001, 0.002])
def test_closed_loop_settles_inside_and_diverges_outside_the_predicted_boundary(T):
    from clients.checks.stability import validate

    inside, outside = validate(T, 0.9), validate(T, 1.1)
    assert inside["settled"] and inside["growth"] < 0.5, inside["growth"]
    assert not outside["settled"], outside["growth"]
