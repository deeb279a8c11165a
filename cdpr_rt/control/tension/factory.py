"""`make_solver`: a tension solver by kind, with its options."""

from __future__ import annotations

from cdpr_rt.control.tension.base import TensionSolverBase
from cdpr_rt.control.tension.closed_form import ClosedFormSolver
from cdpr_rt.control.tension.qp import QPSolver
from cdpr_rt.control.tension.result import SOLVER_KINDS


def make_solver(kind: str, dof: int, n: int, t_min: float, t_max: float, **opts) -> TensionSolverBase:
    """Build a tension solver: ``kind`` in {"closed_form", "qp"}; ``opts`` go to the solver's constructor
    (``fallback``, ``residual_tol``, ``active_tol``, and per kind: closed form ``null_tol``, ``t_ref``,
    ``max_iter``; QP ``tau_ref``, ``max_step``, ``eps``, ``polish``, ``max_iter``, ``rho``)."""
    if kind == "closed_form":
        return ClosedFormSolver(dof, n, t_min, t_max, **opts)
    if kind == "qp":
        return QPSolver(dof, n, t_min, t_max, **opts)
    raise ValueError(f"unknown tension solver kind {kind!r}; expected one of {SOLVER_KINDS}")
