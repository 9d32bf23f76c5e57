"""The solvers' errors, under tandem's one exception tree."""

from __future__ import annotations

from models.errors import TandemError


class SolverError(TandemError):
    """A QP could not be solved: the backend failed, or the problem is infeasible."""


class BackendError(SolverError):
    """A backend raised or returned something unusable; the original error is chained."""
