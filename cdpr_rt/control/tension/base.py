"""What every tension solver shares: bounds validation, the fallbacks for infeasible wrenches, the result
bookkeeping."""

from __future__ import annotations

import math

import numpy as np

from cdpr_rt.control.tension.result import _INF, FALLBACKS, TensionResult


class TensionSolverBase:
    """Common part: bounds, fallbacks, result bookkeeping."""

    kind = ""

    def __init__(
        self,
        dof: int,
        n_cables: int,
        t_min: float,
        t_max: float,
        *,
        fallback: str = "last_feasible",
        residual_tol: float = 1e-6,
        active_tol: float = 1e-6,
    ):
        dof_i, n_i = int(dof), int(n_cables)
        if dof_i != dof or n_i != n_cables or dof_i < 1:
            raise ValueError(f"dof and n_cables must be positive integers, got dof={dof!r}, n_cables={n_cables!r}")
        if n_i <= dof_i:
            raise ValueError(f"a fully constrained robot needs n_cables > dof (got n_cables={n_i}, dof={dof_i})")
        t_min, t_max = float(t_min), float(t_max)
        if not (math.isfinite(t_min) and math.isfinite(t_max)):
            raise ValueError(f"tension bounds must be finite, got t_min={t_min}, t_max={t_max}")
        if t_min < 0.0:
            raise ValueError(f"t_min must be >= 0 (cables only pull), got t_min={t_min}")
        if not t_min < t_max:
            raise ValueError(f"need t_min < t_max, got t_min={t_min}, t_max={t_max}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if not (residual_tol > 0.0 and active_tol >= 0.0):
            raise ValueError("residual_tol must be > 0 and active_tol >= 0")
        self.dof, self.n_cables, self.redundancy = dof_i, n_i, n_i - dof_i
        self.t_min, self.t_max = t_min, t_max
        self.fallback = fallback
        self.residual_tol = float(residual_tol)
        self.active_tol = float(active_tol)
        self._bound_tol = 1e-9 * max(1.0, t_max)  # allowed numerical bound violation (then clipped)
        self._lo_act = t_min + self.active_tol
        self._hi_act = t_max - self.active_tol
        self.result = TensionResult(n_i)
        self._last_feasible = np.zeros(n_i)
        self._have_last = False
        self._last_out = np.zeros(n_i)
        self._have_out = False
        self._tmp = np.zeros(n_i)
        self._tmp_w = np.zeros(dof_i)

    # -- interface -------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the last feasible solution and the previous output."""
        self._have_last = False
        self._have_out = False

    def solve(self, J, w, tau_prev=None) -> TensionResult:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- helpers ----------------------------------------------------------------------------------------------
    def _inputs(self, J, w):
        if type(J) is not np.ndarray:
            J = np.asarray(J, dtype=float)
        if type(w) is not np.ndarray:
            w = np.asarray(w, dtype=float)
        if J.shape != (self.dof, self.n_cables) or w.shape != (self.dof,):
            raise ValueError(f"expected J {(self.dof, self.n_cables)} and w {(self.dof,)}, got {J.shape} and {w.shape}")
        return J, w

    def _res_limit(self, w_norm: float) -> float:
        return self.residual_tol * (w_norm if w_norm > 1.0 else 1.0)

    def _finish_ok(self) -> TensionResult:
        """res.tau holds a feasible tau and res.residual its residual."""
        res = self.result
        np.copyto(self._last_feasible, res.tau)
        self._have_last = True
        np.copyto(self._last_out, res.tau)
        self._have_out = True
        np.less_equal(res.tau, self._lo_act, out=res.active_lower)
        np.greater_equal(res.tau, self._hi_act, out=res.active_upper)
        res.feasible = True
        res.status = "ok"
        return res

    def _finish_infeasible(
        self, J, w, finite_inputs: bool, have_candidate: bool, tau_prev, lo=None, hi=None
    ) -> TensionResult:
        """Apply the fallback. If ``have_candidate``, res.tau holds a finite unclipped candidate."""
        res = self.result
        tau = res.tau
        lo = self.t_min if lo is None else lo
        hi = self.t_max if hi is None else hi
        if self.fallback == "last_feasible" and self._have_last:
            np.copyto(tau, self._last_feasible)
            res.status = "fallback_last"
        elif have_candidate and np.isfinite(tau).all():
            np.clip(tau, lo, hi, out=tau)
            res.status = "clamped"
        else:
            tp = None
            if tau_prev is not None:
                tp = np.asarray(tau_prev, dtype=float)
                if tp.shape != (self.n_cables,) or not np.isfinite(tp).all():
                    tp = None
            if tp is not None:
                np.clip(tp, self.t_min, self.t_max, out=tau)
            else:
                tau.fill(self.t_min)
            res.status = "infeasible"
        if finite_inputs:
            r = float(np.linalg.norm(J @ tau - w))
            res.residual = r if math.isfinite(r) else _INF
        else:
            res.residual = _INF
        np.copyto(self._last_out, tau)
        self._have_out = True
        np.less_equal(tau, self._lo_act, out=res.active_lower)
        np.greater_equal(tau, self._hi_act, out=res.active_upper)
        res.feasible = False
        return res

    def _min_norm_candidate(self, J, w, t_ref) -> bool:
        """res.tau <- the solution of J tau = w closest to t_ref (bounds ignored). False if none is finite."""
        try:
            if t_ref is None:
                tau = np.linalg.lstsq(J, w, rcond=None)[0]
            else:
                tau = t_ref + np.linalg.lstsq(J, w - J @ t_ref, rcond=None)[0]
        except np.linalg.LinAlgError:
            return False
        if not np.isfinite(tau).all():
            return False
        np.copyto(self.result.tau, tau)
        return True
