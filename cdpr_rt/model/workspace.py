"""Wrench-closure and wrench-feasibility tests at a pose (not for the real-time path: they use linprog).

A pose is wrench-closure when J has full row rank and a strictly positive tension vector lies in its null space:
then any wrench can be balanced with large enough pretension. A wrench w is feasible with bounds when some
t_min <= tau <= t_max gives J tau = w.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog


def is_wrench_closure(J: np.ndarray, margin: float = 1e-9) -> bool:
    J = np.asarray(J, float)
    dof, n = J.shape
    if not np.all(np.isfinite(J)) or np.linalg.matrix_rank(J) < dof:
        return False
    # find tau >= 1 with J tau = 0 (scale-free version of tau > 0)
    res = linprog(np.ones(n), A_eq=J, b_eq=np.zeros(dof), bounds=[(1.0, None)] * n, method="highs")
    return bool(res.status == 0 and np.abs(J @ res.x).max() <= 1e-7 * max(1.0, np.abs(res.x).max()) + margin)


def closure_margin(J: np.ndarray) -> float:
    """max over unit-sum tau >= 0 with J tau = 0 of min_i tau_i (> 0 iff wrench closure; larger is safer)."""
    J = np.asarray(J, float)
    dof, n = J.shape
    # variables [tau (n), s]; maximize s s.t. J tau = 0, sum tau = 1, tau_i - s >= 0
    c = np.zeros(n + 1)
    c[-1] = -1.0
    A_eq = np.zeros((dof + 1, n + 1))
    A_eq[:dof, :n] = J
    A_eq[dof, :n] = 1.0
    b_eq = np.zeros(dof + 1)
    b_eq[-1] = 1.0
    A_ub = np.hstack([-np.eye(n), np.ones((n, 1))])
    res = linprog(
        c, A_ub=A_ub, b_ub=np.zeros(n), A_eq=A_eq, b_eq=b_eq, bounds=[(0, None)] * n + [(None, None)], method="highs"
    )
    return float(res.x[-1]) if res.status == 0 else 0.0


def is_wrench_feasible(J: np.ndarray, w: np.ndarray, t_min: float, t_max: float) -> bool:
    J = np.asarray(J, float)
    dof, n = J.shape
    res = linprog(np.zeros(n), A_eq=J, b_eq=np.asarray(w, float), bounds=[(t_min, t_max)] * n, method="highs")
    return bool(res.status == 0)
