"""QP backends behind one interface: `solve(problem) -> Solution`.

Each backend keeps one solver object per problem shape and name, built on the
first call and updated and warm-started on the next ones, which is what makes
a 1 ms loop affordable. Backend exceptions are re-raised as BackendError.
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import proxsuite
from scipy import sparse

from solvers.errors import BackendError
from solvers.problem import QPProblem, Solution

TOLERANCES = {
    "low": {"eps_abs": 1e-5, "eps_rel": 0.0},
    "mid": {"eps_abs": 1e-7, "eps_rel": 0.0},
    "high": {"eps_abs": 1e-9, "eps_rel": 0.0},
}
"""Named accuracy profiles; each backend maps them to its own settings."""


class ProxSuiteBackend:
    """ProxSuite's dense ProxQP, warm-started with the previous result (retried cold if that fails).

    The preconditioner is recomputed at every update: the limits' rows change with the arms' poses.
    """

    name = "proxsuite"

    def __init__(self, tolerance: str = "mid", max_iter: int = 200):
        self.settings = TOLERANCES[tolerance]
        self.max_iter = max_iter
        self._qps: dict[tuple, proxsuite.proxqp.dense.QP] = {}

    def solve(self, problem: QPProblem) -> Solution:
        key = (problem.name, problem.n, problem.n_eq, problem.n_in)
        qp = self._qps.get(key)
        t0 = time.perf_counter()
        try:
            if qp is None:
                qp = proxsuite.proxqp.dense.QP(problem.n, problem.n_eq, problem.n_in)
                qp.settings.eps_abs = self.settings["eps_abs"]
                qp.settings.eps_rel = self.settings["eps_rel"]
                qp.settings.max_iter = self.max_iter
                qp.settings.max_iter_in = self.max_iter
                qp.settings.verbose = False
                qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                qp.init(problem.H, problem.g, _or_none(problem.A), _or_none(problem.b), _or_none(problem.C),
                        _or_none(problem.l), _or_none(problem.u))
                self._qps[key] = qp
            else:
                qp.update(problem.H, problem.g, _or_none(problem.A), _or_none(problem.b), _or_none(problem.C),
                          _or_none(problem.l), _or_none(problem.u), update_preconditioner=True)
            qp.solve()
            retried = False
            if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
                # a warm start from a different active set can stall or be declared infeasible: retry cold
                qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
                qp.solve()
                qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                retried = True
        except Exception as err:  # a backend's own exception type is not ours to leak
            raise BackendError(f"proxsuite failed on {problem.name}: {err}") from err
        elapsed = (time.perf_counter() - t0) * 1e6
        info = qp.results.info
        status = {
            proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED: "solved",
            proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: "infeasible",
            proxsuite.proxqp.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: "infeasible",
            proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: "max_iter",
        }.get(info.status, "failed")
        return Solution(
            x=qp.results.x.copy(),
            y=qp.results.y.copy(),
            z=qp.results.z.copy(),
            status=status,
            iterations=int(info.iter),
            solve_time_us=elapsed,
            backend=self.name,
            extra={"cold_retry": retried},
        )


def _or_none(a: np.ndarray) -> np.ndarray | None:
    return a if a.size else None


class OSQPBackend:
    """OSQP (ADMM) with equalities stacked as l = u rows, warm-started; dense pattern kept fixed."""

    name = "osqp"

    def __init__(self, tolerance: str = "mid", max_iter: int = 20000):
        self.settings = TOLERANCES[tolerance]
        self.max_iter = max_iter
        self._solvers: dict[tuple, osqp.OSQP] = {}

    def solve(self, problem: QPProblem) -> Solution:
        key = (problem.name, problem.n, problem.n_eq, problem.n_in)
        a = np.vstack([problem.A, problem.C]) if problem.n_eq + problem.n_in else np.zeros((0, problem.n))
        lo = np.concatenate([problem.b, problem.l])
        hi = np.concatenate([problem.b, problem.u])
        p_full = np.triu(problem.H)
        solver = self._solvers.get(key)
        t0 = time.perf_counter()
        try:
            if solver is None:
                # every entry structurally present, so later updates keep the pattern
                pattern_p = sparse.triu(np.ones_like(problem.H), format="csc")
                pattern_a = sparse.csc_matrix(np.ones_like(a))
                solver = osqp.OSQP()
                solver.setup(
                    pattern_p, problem.g, pattern_a, lo, hi,
                    eps_abs=self.settings["eps_abs"], eps_rel=self.settings["eps_rel"], max_iter=self.max_iter,
                    polishing=False, verbose=False, warm_starting=True,
                )
                self._solvers[key] = solver
            px = sparse.triu(np.ones_like(problem.H), format="csc")
            px.data[:] = p_full.T[np.triu(np.ones_like(problem.H)).T.astype(bool)]
            ax = sparse.csc_matrix(np.ones_like(a))
            ax.data[:] = a.T.ravel()
            solver.update(Px=px.data, q=problem.g, Ax=ax.data, l=lo, u=hi)
            result = solver.solve(raise_error=False)
        except Exception as err:
            raise BackendError(f"osqp failed on {problem.name}: {err}") from err
        elapsed = (time.perf_counter() - t0) * 1e6
        status_text = str(result.info.status).lower()
        if "solved" in status_text and "inaccurate" not in status_text:
            status = "solved"
        elif "infeasible" in status_text:
            status = "infeasible"
        elif "max" in status_text:
            status = "max_iter"
        else:
            status = "failed"
        y = np.asarray(result.y, dtype=float)
        return Solution(
            x=np.asarray(result.x, dtype=float),
            y=y[: problem.n_eq].copy(),
            z=y[problem.n_eq :].copy(),
            status=status,
            iterations=int(result.info.iter),
            solve_time_us=elapsed,
            backend=self.name,
        )


BACKENDS = {"proxsuite": ProxSuiteBackend, "osqp": OSQPBackend}


def make_backend(name: str, tolerance: str = "mid"):
    """A backend by name (proxsuite or osqp) with a named tolerance profile (low, mid, high)."""
    if name not in BACKENDS:
        raise BackendError(f"unknown QP backend {name!r}: expected one of {', '.join(BACKENDS)}")
    if tolerance not in TOLERANCES:
        raise BackendError(f"unknown tolerance profile {tolerance!r}: expected one of {', '.join(TOLERANCES)}")
    return BACKENDS[name](tolerance)
