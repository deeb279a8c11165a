"""Tension distribution: cable tensions tau (n,) that realise a wrench w (dof,) through J tau = w.

Pure code: no I/O, no clock, no globals. Every solver is a small class built once for a robot,

    solver = make_solver("closed_form" | "qp", dof, n_cables, t_min, t_max, **opts)
    res = solver.solve(J, w, tau_prev=None)      # -> TensionResult
    solver.reset()                                # forget history (last feasible tau, warm start)

with J the (dof x n) structure matrix of the wrench equation J tau = w (see docs/architecture.md) and
t_min < t_max the tension bounds (N, t_min >= 0).

Result object
-------------
``solve`` returns the solver's own preallocated :class:`TensionResult`; it is OVERWRITTEN by the next call to
``solve`` (the hot path allocates almost nothing). Keep a value with ``res.copy()``. Fields:

* ``tau``       (n,) float array, always finite (never NaN) and within [t_min, t_max] (QP: within its box lo/hi);
* ``feasible``  True iff tau satisfies J tau = w (residual within ``residual_tol`` * max(1, |w|)) and the bounds;
* ``residual``  |J tau - w| (2-norm) of the *returned* tau (inf when J or w is not finite);
* ``active_lower`` / ``active_upper``  (n,) bool arrays, cables within ``active_tol`` of t_min / t_max;
* ``status``    "ok" | "fallback_last" | "clamped" | "infeasible" (see below).

Solvers (one module each)
-------------------------
* ``closed_form.ClosedFormSolver`` -- the paper's eq. 25, tau = pinv(J) w + kappa nbar (r = 1: min(tau) = t_min;
  r > 1: minimum-norm tensions by ``active_set.project``); its numpy reference (one SVD), the planar 3 x 4
  kernel and the r = 1, 2 kernel (the spatial 6 x 8; ``nullspace`` and ``active_set.project2``) in Python floats
  sit side by side there.
* ``qp.QPSolver`` -- OSQP, minimise |tau - tau_ref|^2 s.t. J tau = w and the box (with an optional per-cycle
  step limit ``max_step``); for r = 2 the same QP in null-space coordinates (``_solve_reduced``) beside the full
  one (``solve_reference``).
* ``base.TensionSolverBase`` -- what both share: validation, fallbacks, result bookkeeping; ``result`` holds
  :class:`TensionResult`; ``factory.make_solver`` builds a solver by kind.

Infeasible wrenches (and non-finite inputs)
-------------------------------------------
Non-finite J, w (NaN/inf) are treated as infeasible; no NaN ever reaches ``tau``. What is returned when the
wrench cannot be realised is the caller's choice, ``fallback=``:

* ``"last_feasible"`` (default): the last feasible tau since ``reset()``, status "fallback_last" (the residual
  reported is that of this tau for the current J, w). If there is none yet, behaves as "clamp".
* ``"clamp"``: the solver's unbounded candidate clipped into the bounds (for the QP, into lo/hi, so a clamped
  output still respects max_step), status "clamped", with the residual |J tau - w| reported. The candidate is
  the r = 1 solution with min(tau) = t_min when nbar is positive, otherwise the solution of J tau = w closest
  to t_ref / tau_ref ignoring the bounds (the minimum-norm one when there is no reference); for the QP, OSQP's
  own answer when it returned a finite one that failed our residual/bound checks.
* when there is no finite candidate (non-finite J or w) a safe hold is returned instead, status "infeasible":
  tau_prev clipped into the bounds if it is finite, else t_min for every cable; residual inf if J or w is not
  finite.

In every non-"ok" case ``feasible`` is False. Wrong shapes of J or w are programming errors: ValueError.
"""

from cdpr_rt.control.tension.closed_form import ClosedFormSolver
from cdpr_rt.control.tension.factory import make_solver
from cdpr_rt.control.tension.qp import QPSolver
from cdpr_rt.control.tension.result import FALLBACKS, SOLVER_KINDS, TensionResult

__all__ = [
    "TensionResult",
    "ClosedFormSolver",
    "QPSolver",
    "make_solver",
    "SOLVER_KINDS",
    "FALLBACKS",
]
