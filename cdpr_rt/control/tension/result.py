"""The result of a tension solve and the names of the solver kinds and fallbacks."""

from __future__ import annotations

import numpy as np

SOLVER_KINDS = ("closed_form", "qp")
FALLBACKS = ("last_feasible", "clamp")

_INF = float("inf")


class TensionResult:
    """Output of a tension solve. The solver reuses one instance: it is overwritten by the next ``solve``;
    use :meth:`copy` to keep it."""

    __slots__ = ("tau", "feasible", "residual", "active_lower", "active_upper", "status")

    def __init__(self, n: int):
        self.tau = np.zeros(n)
        self.feasible = False
        self.residual = _INF
        self.active_lower = np.zeros(n, dtype=bool)
        self.active_upper = np.zeros(n, dtype=bool)
        self.status = "infeasible"

    def copy(self) -> TensionResult:
        out = TensionResult.__new__(TensionResult)
        out.tau = self.tau.copy()
        out.feasible = self.feasible
        out.residual = self.residual
        out.active_lower = self.active_lower.copy()
        out.active_upper = self.active_upper.copy()
        out.status = self.status
        return out

    def __repr__(self) -> str:
        return (
            f"TensionResult(status={self.status!r}, feasible={self.feasible}, residual={self.residual:.3g}, "
            f"tau={np.array2string(self.tau, precision=4)})"
        )
