"""QP backends behind one interface: `solve(problem) -> Solution`.

Each backend also says, as `tie_weight`, the smallest weight its QPs may give an objective beside one of
weight 1 (0: it takes a positive semidefinite Hessian), and as `primal_tolerance` how far outside a limit
its answer may lie; solvers.distribution's strict modes use both.

Each backend keeps one solver object per problem shape and name, built on the
first call and updated and warm-started on the next ones, which is what makes
a 1 ms loop affordable. Backend exceptions are re-raised as BackendError.
"""

from __future__ import annotations

import time
import warnings

import daqp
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


DAQP_ITERATION_BUDGET = 200
"""Iterations a DAQP solve may take (a whole distribution of the recorded sets took at most 35; an iteration of the
two-arm QP costs about a microsecond here): the bound on a cycle's QP work."""


class DaqpBackend:
    """DAQP's dual active-set solver, one workspace per problem shape: each solve starts from the working set
    the last one ended with (the limits that bound then), which on a 1 ms loop is mostly the answer.

    Active-set: it ends on an exact vertex of its working set, takes a bounded number of iterations
    (`iter_limit`: a QP that runs out of it is a failure, which the distributor counts and answers with its
    fallback), and gives the same answer for the same inputs. It needs a positive definite Hessian.
    """

    name = "daqp"
    tie_weight = 1e-9  # its LDL^T updates take a Hessian this far from singular

    def __init__(self, tolerance: str = "mid", iter_limit: int = DAQP_ITERATION_BUDGET):
        self.primal_tolerance = TOLERANCES[tolerance]["eps_abs"]
        self.iter_limit = iter_limit
        self._models: dict[tuple, daqp.Model] = {}

    def solve(self, problem: QPProblem) -> Solution:
        t0 = time.perf_counter()
        n_eq = problem.A.shape[0]
        if n_eq:
            c = np.vstack([problem.A, problem.C])
            lower, upper = np.concatenate([problem.b, problem.lower]), np.concatenate([problem.b, problem.u])
        else:
            c, lower, upper = problem.C, problem.lower, problem.u
        key = (problem.name, problem.H.shape[0], n_eq, problem.C.shape[0])
        entry = self._models.get(key)
        try:
            if entry is None:
                sense = np.r_[np.full(n_eq, 5), np.zeros(problem.C.shape[0])].astype(np.intc)  # 5: equality
                model = daqp.Model()
                model.setup(problem.H, problem.g, np.ascontiguousarray(c), upper, lower, sense)
                model.settings = {"primal_tol": self.primal_tolerance, "iter_limit": self.iter_limit}
                self._models[key] = entry = [model, problem.H]
            else:
                model, hessian = entry
                if problem.H is hessian or np.array_equal(problem.H, hessian):
                    flag = model.update(f=problem.g, A=c, bupper=upper, blower=lower)
                else:  # a new H refactors
                    flag = model.update(H=problem.H, f=problem.g, A=c, bupper=upper, blower=lower)
                    entry[1] = problem.H
                if flag < 0:
                    raise BackendError(f"daqp could not update its workspace for {problem.name}")
            x, _, flag, info = model.solve()
        except BackendError:
            raise
        except Exception as err:  # a backend's own exception type is not ours to leak
            raise BackendError(f"daqp failed on {problem.name}: {err}") from err
        lam = info["lam"]
        return Solution(x, lam[:n_eq], lam[n_eq:], "solved" if flag > 0 else _DAQP_STATUS.get(flag, "failed"),
                        info["iterations"], (time.perf_counter() - t0) * 1e6, self.name)


_DAQP_STATUS = {-1: "infeasible", -4: "max_iter"}
"""DAQP's exit flags other than success, as Solution.status (the rest: failed)."""


class ProxSuiteBackend:
    """ProxSuite's dense ProxQP, warm-started with the previous result on a short budget, retried cold.

    A warm start from a different active set can stall: on the recorded frictional problems it ran the
    whole budget (200 x 200 iterations, far too long for the loop) where a cold start takes a few tens. So the
    warm attempt gets `warm_max_iter` outer and inner iterations and the cold retry the whole budget (then,
    where even that fails, the warm start with the whole budget: the loop's frictional run needs it twice).
    The preconditioner is recomputed at every update: the limits' rows change with the arms' poses.
    """

    name = "proxsuite"
    tie_weight = 0.0

    def __init__(self, tolerance: str = "mid", max_iter: int = 200, warm_max_iter: int = 20):
        self.settings = TOLERANCES[tolerance]
        self.primal_tolerance = self.settings["eps_abs"]
        self.max_iter = max_iter
        self.warm_max_iter = warm_max_iter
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
                        _or_none(problem.lower), _or_none(problem.u))
                self._qps[key] = qp
                qp.solve()
                warm = False
            else:
                qp.update(problem.H, problem.g, _or_none(problem.A), _or_none(problem.b), _or_none(problem.C),
                          _or_none(problem.lower), _or_none(problem.u), update_preconditioner=True)
                previous = (qp.results.x.copy(), qp.results.y.copy(), qp.results.z.copy())
                qp.settings.max_iter = qp.settings.max_iter_in = self.warm_max_iter
                qp.solve()
                warm = True
            iterations = int(qp.results.info.iter)
            retried = False
            if warm and qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
                # the warm start stalled or was declared infeasible: cold, with the whole budget; where that
                # fails too, the warm start again with the whole budget (the old answer, kept above)
                retried = True
                try:
                    qp.settings.max_iter = qp.settings.max_iter_in = self.max_iter
                    qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
                    qp.solve()
                    iterations += int(qp.results.info.iter)
                    if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
                        qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
                        qp.solve(*previous)
                        iterations += int(qp.results.info.iter)
                finally:
                    qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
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
            iterations=iterations,  # every attempt's
            solve_time_us=elapsed,
            backend=self.name,
            extra={"cold_retry": retried},
        )


def _or_none(a: np.ndarray) -> np.ndarray | None:
    return a if a.size else None


class OSQPBackend:
    """OSQP (ADMM) with equalities stacked as l = u rows, warm-started; dense pattern kept fixed."""

    name = "osqp"
    tie_weight = 0.0

    def __init__(self, tolerance: str = "mid", max_iter: int = 20000):
        self.settings = TOLERANCES[tolerance]
        self.primal_tolerance = self.settings["eps_abs"]
        self.max_iter = max_iter
        self._solvers: dict[tuple, osqp.OSQP] = {}

    def solve(self, problem: QPProblem) -> Solution:
        key = (problem.name, problem.n, problem.n_eq, problem.n_in)
        a = np.vstack([problem.A, problem.C]) if problem.n_eq + problem.n_in else np.zeros((0, problem.n))
        lo = np.concatenate([problem.b, problem.lower])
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


SEMIDEFINITE_OK = ("osqp", "proxqp")
"""Solvers, by their qpsolvers or CasADi name, that take a positive semidefinite Hessian."""

DEFINITE_TIE_WEIGHT = 1e-7
"""The tie weight (`tie_weight`) of the other solvers: some take a Hessian with weights 1 and 1e-9 beside
each other for singular."""


def _split_inequalities(problem: QPProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """lower <= C x <= u as G x <= h, finite sides only; returns G, h and the row and sign of each G row."""
    rows, signs = [], []
    for i in range(problem.n_in):
        if np.isfinite(problem.u[i]):
            rows.append(i), signs.append(1.0)
        if np.isfinite(problem.lower[i]):
            rows.append(i), signs.append(-1.0)
    rows, signs = np.array(rows, dtype=int), np.array(signs)
    g = problem.C[rows] * signs[:, None] if rows.size else np.zeros((0, problem.n))
    h = np.where(signs > 0, problem.u[rows], -problem.lower[rows]) if rows.size else np.zeros(0)
    return g, h, rows, signs


class QpsolversBackend:
    """Any solver qpsolvers finds installed, through its Problem / solve_problem interface (no warm start)."""

    def __init__(self, solver: str, tolerance: str = "mid"):
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise BackendError(
                f"qpsolvers has no installed solver {solver!r}: installed are {', '.join(qpsolvers.available_solvers)}"
            )
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self.primal_tolerance = TOLERANCES[tolerance]["eps_abs"]
        self.tie_weight = 0.0 if solver in SEMIDEFINITE_OK else DEFINITE_TIE_WEIGHT
        self.settings = TOLERANCES[tolerance]

    def solve(self, problem: QPProblem) -> Solution:
        import qpsolvers
        from qpsolvers.warnings import SparseConversionWarning

        g, h, rows, signs = _split_inequalities(problem)
        qp = qpsolvers.Problem(problem.H, problem.g, g if h.size else None, h if h.size else None,
                               problem.A if problem.n_eq else None, problem.b if problem.n_eq else None)
        opts = ({"primal_tol": self.settings["eps_abs"]} if self.solver == "daqp"
                else {"eps_abs": self.settings["eps_abs"], "eps_rel": self.settings["eps_rel"]})
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():  # dense matrices converted for sparse solvers: expected here
                warnings.simplefilter("ignore", SparseConversionWarning)
                result = qpsolvers.solve_problem(qp, solver=self.solver, **opts)
        except Exception as err:
            raise BackendError(f"{self.name} failed on {problem.name}: {err}") from err
        elapsed = (time.perf_counter() - t0) * 1e6
        found = bool(result.found) and result.x is not None
        x = np.asarray(result.x, dtype=float) if result.x is not None else np.full(problem.n, np.nan)
        z = np.zeros(problem.n_in)
        if found and result.z is not None and rows.size:
            np.add.at(z, rows, signs * np.asarray(result.z, dtype=float))
        y = np.asarray(result.y, dtype=float) if found and result.y is not None else np.zeros(problem.n_eq)
        return Solution(x=x, y=y, z=z, status="solved" if found else "failed", iterations=0,
                        solve_time_us=elapsed, backend=self.name)


class CasadiBackend:
    """A CasADi conic plugin (qpoases, daqp, hpipm, highs, ...); the solver is built once per problem shape."""

    def __init__(self, plugin: str, tolerance: str = "mid"):
        import casadi

        if not casadi.has_conic(plugin):
            raise BackendError(f"CasADi has no conic plugin {plugin!r}")
        self.plugin = plugin
        self.name = f"casadi:{plugin}"
        self.primal_tolerance = TOLERANCES[tolerance]["eps_abs"]
        self.tie_weight = 0.0 if plugin in SEMIDEFINITE_OK else DEFINITE_TIE_WEIGHT
        self.tolerance = tolerance
        self._solvers: dict[tuple, object] = {}

    def _options(self) -> dict:
        eps = TOLERANCES[self.tolerance]["eps_abs"]
        base = {"error_on_fail": False}
        plugin_opts = {
            "qpoases": {"printLevel": "none", "terminationTolerance": eps},
            "daqp": {"daqp": {"primal_tol": eps}},
            "osqp": {"osqp": {"verbose": False, "eps_abs": eps, "eps_rel": 0.0}},
            "proxqp": {"proxqp": {"eps_abs": eps}},
            "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
            "highs": {"highs": {"output_flag": False, "time_limit": 0.5}},
        }.get(self.plugin, {})
        return {**base, **plugin_opts}

    def solve(self, problem: QPProblem) -> Solution:
        import casadi

        key = (problem.name, problem.n, problem.n_eq, problem.n_in)
        a = np.vstack([problem.A, problem.C]) if problem.n_eq + problem.n_in else np.zeros((0, problem.n))
        lo = np.concatenate([problem.b, problem.lower])
        hi = np.concatenate([problem.b, problem.u])
        t0 = time.perf_counter()
        try:
            solver = self._solvers.get(key)
            if solver is None:
                spec = {"h": casadi.DM(np.ones_like(problem.H)).sparsity(), "a": casadi.DM(np.ones_like(a)).sparsity()}
                solver = casadi.conic(f"tandem_{self.plugin}", self.plugin, spec, self._options())
                self._solvers[key] = solver
            out = solver(h=problem.H, g=problem.g, a=a, lba=lo, uba=hi)
            stats = solver.stats()
        except Exception as err:
            raise BackendError(f"{self.name} failed on {problem.name}: {err}") from err
        elapsed = (time.perf_counter() - t0) * 1e6
        lam = np.asarray(out["lam_a"]).ravel()
        ok = bool(stats.get("success", False))
        return Solution(x=np.asarray(out["x"]).ravel(), y=lam[: problem.n_eq].copy(), z=lam[problem.n_eq :].copy(),
                        status="solved" if ok else "failed", iterations=int(stats.get("iter_count", 0) or 0),
                        solve_time_us=elapsed, backend=self.name)


BACKENDS = {"proxsuite": ProxSuiteBackend, "osqp": OSQPBackend, "daqp": DaqpBackend}
"""The backends of the 1 ms loop; qpsolvers:NAME and casadi:PLUGIN are built by make_backend."""


def available_backends() -> list[str]:
    """Every backend name make_backend accepts on this machine."""
    import casadi
    import qpsolvers

    names = list(BACKENDS) + [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    # hpipm is left out: CasADi's interface wants an optimal-control structure, not a dense QP
    names += [f"casadi:{p}" for p in ("qpoases", "daqp", "osqp", "proxqp", "qrqp", "highs") if casadi.has_conic(p)]
    return names


def make_backend(name: str, tolerance: str = "mid"):
    """A backend by name: proxsuite, osqp, qpsolvers:SOLVER or casadi:PLUGIN, with a tolerance profile."""
    if tolerance not in TOLERANCES:
        raise BackendError(f"unknown tolerance profile {tolerance!r}: expected one of {', '.join(TOLERANCES)}")
    if name.startswith("qpsolvers:"):
        return QpsolversBackend(name.split(":", 1)[1], tolerance)
    if name.startswith("casadi:"):
        return CasadiBackend(name.split(":", 1)[1], tolerance)
    if name not in BACKENDS:
        raise BackendError(
            f"unknown QP backend {name!r}: expected one of {', '.join(BACKENDS)}, qpsolvers:SOLVER or casadi:PLUGIN"
        )
    return BACKENDS[name](tolerance)
