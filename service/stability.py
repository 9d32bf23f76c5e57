"""Stability of the target impedance with the loop delay: the paper's section 4, eqs. (10)-(13), and beyond.

The united impedance M r'' + B r' + K r = F (eq. 10, omega_n = sqrt(K/M),
xi = B / (2 sqrt(K M))) with the feedback delayed by 2T (eq. 11) has the
characteristic quasi-polynomial

    s^2 + (2 xi omega_n s + omega_n^2) e^{-2Ts} = 0.

Four answers to "how large may omega_n be", each for a given xi and T:

- paper: eq. (13), omega_n < 2 xi / T and omega_n < 1 / (2 xi T);
- routh_hurwitz: all of the Routh-Hurwitz conditions for the cubic (12) that
  the first-order Pade approximation e^{-2Ts} = (1 - Ts) / (1 + Ts) gives;
  eq. (13) keeps two of them and drops the one that binds;
- exact_delay: the first crossing of the imaginary axis by the roots of the
  quasi-polynomial (zero phase margin of the delayed loop);
- discrete: the sampled loop as it runs, period T with `delay_steps` periods
  of delay (LOOP_DELAY, measured, by default), the expected acceleration
  integrated by semi-implicit Euler.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

METHODS = ("paper", "routh_hurwitz", "exact_delay", "discrete")

LOOP_DELAY = 0
"""Periods of delay in tandem's loop beyond the sampling itself, as measured.

The HIC closes on the object state sampled in the same cycle it commands (the
plant's encoders are read at the end of each period, the torques act over the
next). The in-process validation (clients/checks/stability.py) finds the
loop's boundary within 10 % of the sampled model with this delay at T = 1 and
2 ms: settled at 0.9 times the predicted omega_max, diverging at 1.1 times.
The paper's 2T (delay 2) is the conservative choice for a slower cell.
"""


def characteristic_cubic(omega: float, xi: float, T: float) -> np.ndarray:
    """Coefficients [a3, a2, a1, a0] of eq. (12): T s^3 + (1 - 2 xi w T) s^2 + (2 xi w - w^2 T) s + w^2."""
    return np.array([T, 1.0 - 2.0 * xi * omega * T, 2.0 * xi * omega - omega**2 * T, omega**2])


def routh_hurwitz_stable(omega: float, xi: float, T: float) -> bool:
    """All Routh-Hurwitz conditions of the cubic: every coefficient positive and a2 a1 > a3 a0."""
    a3, a2, a1, a0 = characteristic_cubic(omega, xi, T)
    return bool(a3 > 0 and a2 > 0 and a1 > 0 and a0 > 0 and a2 * a1 > a3 * a0)


def paper_stable(omega: float, xi: float, T: float) -> bool:
    """The paper's eq. (13)."""
    return bool(omega < 2.0 * xi / T and omega < 1.0 / (2.0 * xi * T))


def omega_max_paper(xi: float, T: float) -> float:
    """Largest omega_n [rad/s] by eq. (13)."""
    return min(2.0 * xi / T, 1.0 / (2.0 * xi * T))


def omega_max_routh_hurwitz(xi: float, T: float) -> float:
    """Largest omega_n [rad/s] by all the Routh-Hurwitz conditions of the cubic (12).

    With x = omega_n T the determinant condition a2 a1 > a3 a0 reads
    xi x^2 - (1 + 2 xi^2) x + xi > 0, whose smaller root is
    x- = ((1 + 2 xi^2) - sqrt(1 + 4 xi^4)) / (2 xi); it lies below both of the
    paper's bounds 2 xi and 1 / (2 xi) for every xi > 0, so it is the bound.
    """
    x_minus = ((1.0 + 2.0 * xi**2) - np.sqrt(1.0 + 4.0 * xi**4)) / (2.0 * xi)
    return float(min(x_minus, 2.0 * xi, 1.0 / (2.0 * xi)) / T)


def crossover(omega: float, xi: float) -> float:
    """Frequency [rad/s] where |2 xi w s + w^2| / |s|^2 = 1 on s = j Omega (the loop's gain crossover)."""
    return omega * np.sqrt(2.0 * xi**2 + np.sqrt(4.0 * xi**4 + 1.0))


def phase_margin(omega: float, xi: float, T: float) -> float:
    """Phase margin [rad] of L(s) = (2 xi w s + w^2) e^{-2Ts} / s^2, the delayed impedance loop."""
    wc = crossover(omega, xi)
    return float(np.arctan2(2.0 * xi * omega * wc, omega**2) - 2.0 * T * wc)


def omega_max_exact_delay(xi: float, T: float) -> float:
    """Largest omega_n [rad/s] with the exact delay e^{-2Ts}: where the phase margin reaches zero.

    The margin falls monotonically with omega_n (the crossover grows linearly,
    the lead term stays fixed), so the boundary is the first imaginary-axis
    crossing of the quasi-polynomial's roots.
    """
    hi = 1.0 / T
    while phase_margin(hi, xi, T) > 0:
        hi *= 2.0
    return float(brentq(lambda w: phase_margin(w, xi, T), 1e-9, hi, xtol=1e-10))


def discrete_matrix(omega: float, xi: float, T: float, delay_steps: int) -> np.ndarray:
    """State transition of the sampled impedance loop with `delay_steps` periods of feedback delay.

    a_k = -(2 xi w v_{k-d} + w^2 r_{k-d}); v_{k+1} = v_k + T a_k; r_{k+1} = r_k + T v_{k+1}
    (semi-implicit Euler, as service/coordination/hic.py integrates the expected acceleration).
    The state holds r and v now and for the d past periods.
    """
    d = delay_steps
    n = 2 * (d + 1)  # [r_k, v_k, r_{k-1}, v_{k-1}, ..., r_{k-d}, v_{k-d}]
    a = np.zeros((n, n))
    kr, kv = -omega**2, -2.0 * xi * omega
    # a_k uses the oldest sample
    acc = np.zeros(n)
    acc[2 * d] += kr
    acc[2 * d + 1] += kv
    # v_{k+1} = v_k + T a_k
    a[1, 1] = 1.0
    a[1] += T * acc
    # r_{k+1} = r_k + T v_{k+1}
    a[0, 0] = 1.0
    a[0] += T * a[1]
    # shift the history
    for j in range(1, d + 1):
        a[2 * j, 2 * (j - 1)] = 1.0
        a[2 * j + 1, 2 * (j - 1) + 1] = 1.0
    return a


def discrete_stable(omega: float, xi: float, T: float, delay_steps: int = LOOP_DELAY) -> bool:
    """Spectral radius of the sampled loop below one."""
    return bool(np.max(np.abs(np.linalg.eigvals(discrete_matrix(omega, xi, T, delay_steps)))) < 1.0)


def omega_max_discrete(xi: float, T: float, delay_steps: int = LOOP_DELAY) -> float:
    """Largest omega_n [rad/s] of the stable region that starts at small omega_n, for the sampled loop."""
    lo, hi = 1e-6 / T, 1e-3 / T
    if not discrete_stable(lo, xi, T, delay_steps):
        return 0.0
    while discrete_stable(hi, xi, T, delay_steps):
        lo, hi = hi, hi * 2.0
        if hi > 1e3 / T:
            return float("inf")
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if discrete_stable(mid, xi, T, delay_steps) else (lo, mid)
    return float(lo)


def omega_max_by(method: str, xi: float, T: float, delay_steps: int = LOOP_DELAY) -> float:
    """The largest stable omega_n [rad/s] by one of METHODS."""
    if method == "discrete":
        return omega_max_discrete(xi, T, delay_steps)
    bounds = {"paper": omega_max_paper, "routh_hurwitz": omega_max_routh_hurwitz, "exact_delay": omega_max_exact_delay}
    if method not in bounds:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    return bounds[method](xi, T)


def omega_max(xi: float, T: float, delay_steps: int = LOOP_DELAY) -> dict[str, float]:
    """The largest stable omega_n [rad/s] by every method."""
    return {method: omega_max_by(method, xi, T, delay_steps) for method in METHODS}


def choose_parameters(mass: float, T: float, xi: float = 1.0, margin: float = 0.5, delay_steps: int = LOOP_DELAY,
                      method: str = "discrete") -> dict[str, float]:
    """Target impedance for a position direction: omega_n = margin * (the method's largest stable omega_n).

    Returns omega_n [rad/s], xi, M [kg], B = 2 xi omega_n M [N s/m], K = omega_n^2 M [N/m]. In a force
    direction K is the environment's stiffness k_e, not a choice: use omega_n = sqrt(k_e / M) to check it.
    """
    if not 0.0 < margin < 1.0:
        raise ValueError(f"margin must be in (0, 1), got {margin}")
    bound = omega_max_by(method, xi, T, delay_steps)
    w = margin * bound
    return {"omega_n": w, "xi": xi, "M": mass, "B": 2.0 * xi * w * mass, "K": w**2 * mass,
            "omega_max": bound, "method": method, "margin": margin, "T": T}


def stable_cycle_ticks(mass, damping, stiffness, T: float, margin: float = 0.5, method: str = "exact_delay",
                       limit: int = 10) -> int:
    """How many periods T one coordination cycle may integrate over and keep the target impedance stable.

    A real-time service that skipped ticks integrates its next cycle over them (dt = m T). This is the
    largest m <= limit for which every direction's omega_n = sqrt(K/M) stays within `margin` of the
    method's bound at period m T (exact_delay: the paper's 2T delay, no approximation), and m T B/M within
    `margin` of Euler's 2 (a direction of damping alone); at least 1.
    mass [kg, kg m^2], damping, stiffness: per direction (six each, as the task's impedance).
    """
    directions, rates = [], []
    for m_d, b_d, k_d in zip(mass, damping, stiffness):
        rates.append(b_d / m_d)  # [1/s]: Euler on the damping alone is stable while dt B/M < 2
        if k_d > 0.0:
            directions.append((np.sqrt(k_d / m_d), b_d / (2.0 * np.sqrt(k_d * m_d))))
    ticks = 1
    for m in range(2, limit + 1):
        if (all(w <= margin * omega_max_by(method, xi, m * T) for w, xi in directions)
                and all(rate * m * T <= margin * 2.0 for rate in rates)):
            ticks = m
        else:
            break
    return ticks


def plot_regions(periods: list[float], path: str, delay_steps: int = LOOP_DELAY, xis: np.ndarray | None = None) -> None:
    """The paper's Fig. 4 redrawn: the stable omega_n below each method's boundary, one panel per T."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xis = np.linspace(0.05, 3.0, 120) if xis is None else xis
    fig, axes = plt.subplots(1, len(periods), figsize=(4.2 * len(periods), 4.2), squeeze=False)
    styles = {"paper": ("k--", "paper, eq. (13)"), "routh_hurwitz": ("C0-", "Routh-Hurwitz, all conditions"),
              "exact_delay": ("C1-", "exact delay e^{-2Ts}"),
              "discrete": ("C2-", f"sampled loop, delay {delay_steps} T")}
    for ax, T in zip(axes[0], periods):
        bounds = {m: np.array([omega_max_by(m, xi, T, delay_steps) for xi in xis]) for m in METHODS}
        ax.fill_between(xis, 0, bounds["discrete"], color="C2", alpha=0.15, label="stable as it runs")
        for m in METHODS:
            style, label = styles[m]
            ax.plot(xis, bounds[m], style, label=label)
        ax.set(xlabel="xi_d", ylabel="omega_n [rad/s]", title=f"T = {T * 1e3:g} ms",
               ylim=(0, 1.1 * bounds["paper"].max()))
        ax.legend(fontsize=7)
    fig.suptitle("Stability region of the target impedance (the paper's Fig. 4, corrected)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
