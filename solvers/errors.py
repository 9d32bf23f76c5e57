"""The solvers' errors, under tandem's one exception tree."""

from __future__ import annotations

from models.errors import TandemError


class SolverError(TandemError):
    """A QP could not be solved: the backend failed, or the problem is infeasible."""


class InfeasibleError(SolverError):
    """The constraints admit no solution (the backend said so)."""


class BackendError(SolverError):
    """A backend raised or returned something unusable; the original error is chained."""
