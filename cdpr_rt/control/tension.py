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

Solvers
-------
``ClosedFormSolver`` -- the paper's eq. 25, tau = pinv(J) w + kappa nbar.

* r = n - dof = 1: nbar spans the 1-D null space of J. For 3 x 4 (planar, 4 cables) it is computed in plain
  Python floats as the generalized cross product of the rows of J (signed 3x3 minors), the particular solution by
  Cramer's rule on the best-conditioned 3x3 column subset (any particular solution gives the same line
  p + R nbar, so the result equals pinv(J) w + kappa nbar). Other r = 1 shapes use one SVD. nbar is oriented to
  be positive; if its entries are not all of one strict sign the pose is not wrench-closure and the wrench is
  reported infeasible. kappa is then the smallest value giving tau >= t_min, i.e. min(tau) == t_min exactly (the
  minimum-tension solution); the wrench is feasible iff then max(tau) <= t_max (for r = 1 this test is exact:
  raising kappa raises every tension).
* r > 1 (e.g. spatial 6 x 8): minimum-norm tensions, minimise |tau - t_ref|^2 (t_ref = 0 by default, i.e.
  |tau|^2) s.t. J tau = w, t_min <= tau <= t_max. Method: one SVD of J gives the minimum-norm particular solution
  p = pinv(J) w and an orthonormal null-space basis N (n x r); with tau = p + N lam the problem is the Euclidean
  projection of lam0 = N^T t_ref onto the polytope {lam : t_min - p <= N lam <= t_max - p} in R^r, solved exactly
  by the Goldfarb-Idnani dual active-set method (identity Hessian; starts at the unconstrained optimum, adds the
  most violated bound, drops constraints whose multiplier would turn negative; finite, deterministic, and it
  proves infeasibility when the dual step is unbounded). Both bounds are constraints, so "infeasible" means no
  tension in the box realises w (a lower-bound-only minimum-norm solution followed by a t_max check could
  reject feasible wrenches).

``QPSolver`` -- OSQP, minimise |tau - tau_ref|^2 s.t. J tau = w, lo <= tau <= hi where lo/hi are [t_min, t_max]
intersected, when ``max_step`` > 0, with [tau_prev - max_step, tau_prev + max_step] (tau_prev first clipped into
[t_min, t_max] so the box is never empty; tau_prev=None, or a non-finite one, uses the solver's previous
output; on the first solve after construction/reset there is no step limit). tau_ref defaults to
the mid tension (t_min + t_max) / 2. The problem is set up once with A = [J; I] (fixed CSC pattern: a dense
dof x n block plus the identity rows); each cycle only updates A's values and l/u, warm-started from the
previous solution, with eps 1e-7 and solution polishing. OSQP's status is checked and so are the residual
and the bounds, independently of OSQP.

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

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "TensionResult",
    "ClosedFormSolver",
    "QPSolver",
    "make_solver",
    "SOLVER_KINDS",
    "FALLBACKS",
]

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

    def copy(self) -> "TensionResult":
        out = TensionResult.__new__(TensionResult)
        out.tau = self.tau.copy()
        out.feasible = self.feasible
        out.residual = self.residual
        out.active_lower = self.active_lower.copy()
        out.active_upper = self.active_upper.copy()
        out.status = self.status
        return out

    def __repr__(self) -> str:
        return (f"TensionResult(status={self.status!r}, feasible={self.feasible}, residual={self.residual:.3g}, "
                f"tau={np.array2string(self.tau, precision=4)})")


class _TensionSolver:
    """Common part: bounds, fallbacks, result bookkeeping."""

    kind = ""

    def __init__(self, dof: int, n_cables: int, t_min: float, t_max: float, *,
                 fallback: str = "last_feasible", residual_tol: float = 1e-6, active_tol: float = 1e-6):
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
        self._bound_tol = 1e-9 * max(1.0, t_max)      # allowed numerical bound violation (then clipped)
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
            raise ValueError(f"expected J {(self.dof, self.n_cables)} and w {(self.dof,)}, "
                             f"got {J.shape} and {w.shape}")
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

    def _finish_ok_list(self, xl: list) -> TensionResult:
        """Like _finish_ok for a feasible tau given as a list (cheaper than numpy ufuncs for small n);
        res.residual must be set."""
        res = self.result
        res.tau[:] = xl
        self._last_feasible[:] = xl
        self._have_last = True
        self._last_out[:] = xl
        self._have_out = True
        lo_a, hi_a = self._lo_act, self._hi_act
        res.active_lower[:] = [v <= lo_a for v in xl]
        res.active_upper[:] = [v >= hi_a for v in xl]
        res.feasible = True
        res.status = "ok"
        return res

    def _finish_infeasible(self, J, w, finite_inputs: bool, have_candidate: bool, tau_prev,
                           lo=None, hi=None) -> TensionResult:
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


# ---------------------------------------------------------------------------------------------------------------
# Closed form (eq. 25)
# ---------------------------------------------------------------------------------------------------------------

class ClosedFormSolver(_TensionSolver):
    """Paper eq. 25, tau = pinv(J) w + kappa nbar, min(tau) = t_min (r = 1); minimum-norm active set (r > 1).

    Options: ``fallback``, ``residual_tol`` (relative equality tolerance, default 1e-6), ``active_tol`` (N),
    ``null_tol`` (r = 1: |nbar_i| <= null_tol * max|nbar| counts as a sign change, i.e. no wrench closure;
    also the relative rank threshold), ``t_ref`` (r > 1: minimise |tau - t_ref|^2; default None = |tau|^2),
    ``max_iter`` (r > 1 active-set iterations, default 10 * (2 n + r)).
    """

    kind = "closed_form"

    def __init__(self, dof: int, n_cables: int, t_min: float, t_max: float, *, fallback: str = "last_feasible",
                 residual_tol: float = 1e-6, active_tol: float = 1e-6, null_tol: float = 1e-9,
                 t_ref=None, max_iter: int | None = None):
        super().__init__(dof, n_cables, t_min, t_max, fallback=fallback, residual_tol=residual_tol,
                         active_tol=active_tol)
        if not 0.0 < null_tol < 1.0:
            raise ValueError(f"null_tol must be in (0, 1), got {null_tol}")
        self.null_tol = float(null_tol)
        n, r = self.n_cables, self.redundancy
        if t_ref is None:
            self.t_ref = None
        else:
            t_ref_a = np.broadcast_to(np.asarray(t_ref, dtype=float), (n,)).copy()
            if not np.isfinite(t_ref_a).all():
                raise ValueError("t_ref must be finite")
            self.t_ref = t_ref_a
        self.max_iter = int(max_iter) if max_iter is not None else 10 * (2 * n + r)
        self._fast34 = (self.dof == 3 and n == 4)
        self._nbar = np.zeros(n)
        self._ones_tmin = np.full(n, self.t_min)
        self.last_iterations = 0           # active-set iterations of the last r > 1 solve (diagnostic)

    # -- public -----------------------------------------------------------------------------------------------
    def solve(self, J, w, tau_prev=None) -> TensionResult:
        """Distribute w over the cables. Returns ``self.result`` (overwritten by the next call)."""
        J, w = self._inputs(J, w)
        if self._fast34:
            return self._solve34(J, w, tau_prev)
        return self._solve_numpy(J, w, tau_prev)

    # -- 3 x 4 in plain floats -------------------------------------------------------------------------------
    def _solve34(self, J, w, tau_prev):
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3) = J.tolist()
        w0, w1, w2 = w.tolist()
        s = a0 + a1 + a2 + a3 + b0 + b1 + b2 + b3 + c0 + c1 + c2 + c3 + w0 + w1 + w2
        if s - s != 0.0:                      # NaN or inf somewhere (sum of finite values is finite)
            return self._finish_infeasible(J, w, False, False, tau_prev)
        # 2x2 minors of rows b, c
        m01 = b0 * c1 - b1 * c0
        m02 = b0 * c2 - b2 * c0
        m03 = b0 * c3 - b3 * c0
        m12 = b1 * c2 - b2 * c1
        m13 = b1 * c3 - b3 * c1
        m23 = b2 * c3 - b3 * c2
        # generalized cross product of the rows: J @ n = 0
        n0 = a1 * m23 - a2 * m13 + a3 * m12
        n1 = -(a0 * m23 - a2 * m03 + a3 * m02)
        n2 = a0 * m13 - a1 * m03 + a3 * m01
        n3 = -(a0 * m12 - a1 * m02 + a2 * m01)
        an0, an1, an2, an3 = abs(n0), abs(n1), abs(n2), abs(n3)
        nmax = max(an0, an1, an2, an3)
        ra = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
        rb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
        rc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3)
        if not nmax > self.null_tol * ra * rb * rc:      # rank-deficient J (Hadamard bound scale)
            return self._candidate_or_fail(J, w, tau_prev)
        # particular solution: Cramer on the 3 columns with the largest minor, the dropped column's entry 0
        # (det of columns (x, y, z) of [J | w] expanded along row a with the minors of rows b, c)
        # det(cols x, y, z) = a_x m_yz - a_y m_xz + a_z m_xy with m_xy = b_x c_y - b_y c_x; for the column w:
        # mw_j = m_jw = b_j w2 - w1 c_j (so m_wj = -mw_j)
        mw0 = b0 * w2 - w1 * c0
        mw1 = b1 * w2 - w1 * c1
        mw2 = b2 * w2 - w1 * c2
        mw3 = b3 * w2 - w1 * c3
        if nmax == an3:      # columns 0, 1, 2 ; D = det(0,1,2) = -n3
            D = -n3
            x0 = (w0 * m12 - a1 * (-mw2) + a2 * (-mw1)) / D      # det(w,1,2)
            x1 = (a0 * (-mw2) - w0 * m02 + a2 * mw0) / D         # det(0,w,2)
            x2 = (a0 * mw1 - a1 * mw0 + w0 * m01) / D            # det(0,1,w)
            x3 = 0.0
        elif nmax == an2:    # columns 0, 1, 3 ; D = det(0,1,3) = n2
            D = n2
            x0 = (w0 * m13 - a1 * (-mw3) + a3 * (-mw1)) / D
            x1 = (a0 * (-mw3) - w0 * m03 + a3 * mw0) / D
            x3 = (a0 * mw1 - a1 * mw0 + w0 * m01) / D
            x2 = 0.0
        elif nmax == an1:    # columns 0, 2, 3 ; D = det(0,2,3) = -n1
            D = -n1
            x0 = (w0 * m23 - a2 * (-mw3) + a3 * (-mw2)) / D
            x2 = (a0 * (-mw3) - w0 * m03 + a3 * mw0) / D
            x3 = (a0 * mw2 - a2 * mw0 + w0 * m02) / D
            x1 = 0.0
        else:                # columns 1, 2, 3 ; D = det(1,2,3) = n0
            D = n0
            x1 = (w0 * m23 - a2 * (-mw3) + a3 * (-mw2)) / D
            x2 = (a1 * (-mw3) - w0 * m13 + a3 * mw1) / D
            x3 = (a1 * mw2 - a2 * mw1 + w0 * m12) / D
            x0 = 0.0
        if n0 < 0.0:
            n0, n1, n2, n3 = -n0, -n1, -n2, -n3
        ntol = self.null_tol * nmax
        res = self.result
        tau = res.tau
        if not (n0 > ntol and n1 > ntol and n2 > ntol and n3 > ntol):
            # no wrench closure: candidate = minimum-norm solution p - (p.n / n.n) n
            k = (x0 * n0 + x1 * n1 + x2 * n2 + x3 * n3) / (n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
            tau[0] = x0 - k * n0
            tau[1] = x1 - k * n1
            tau[2] = x2 - k * n2
            tau[3] = x3 - k * n3
            return self._finish_infeasible(J, w, True, True, tau_prev)
        tmin = self.t_min
        k0 = (tmin - x0) / n0
        k1 = (tmin - x1) / n1
        k2 = (tmin - x2) / n2
        k3 = (tmin - x3) / n3
        kap = max(k0, k1, k2, k3)
        t0 = x0 + kap * n0
        t1 = x1 + kap * n1
        t2 = x2 + kap * n2
        t3 = x3 + kap * n3
        if kap == k0:
            t0 = tmin
        elif kap == k1:
            t1 = tmin
        elif kap == k2:
            t2 = tmin
        else:
            t3 = tmin
        e0 = a0 * t0 + a1 * t1 + a2 * t2 + a3 * t3 - w0
        e1 = b0 * t0 + b1 * t1 + b2 * t2 + b3 * t3 - w1
        e2 = c0 * t0 + c1 * t1 + c2 * t2 + c3 * t3 - w2
        resid = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        wn = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        tau[0] = t0
        tau[1] = t1
        tau[2] = t2
        tau[3] = t3
        tmax = self.t_max
        if not (t0 <= tmax and t1 <= tmax and t2 <= tmax and t3 <= tmax and resid <= self._res_limit(wn)):
            return self._finish_infeasible(J, w, True, True, tau_prev)
        res.residual = resid
        # bookkeeping inline (cheaper than the numpy ufuncs for 4 entries)
        lf = self._last_feasible
        lf[0] = t0
        lf[1] = t1
        lf[2] = t2
        lf[3] = t3
        self._have_last = True
        np.copyto(self._last_out, lf)
        self._have_out = True
        lo, hi = self._lo_act, self._hi_act
        al, au = res.active_lower, res.active_upper
        al[0] = t0 <= lo
        al[1] = t1 <= lo
        al[2] = t2 <= lo
        al[3] = t3 <= lo
        au[0] = t0 >= hi
        au[1] = t1 >= hi
        au[2] = t2 >= hi
        au[3] = t3 >= hi
        res.feasible = True
        res.status = "ok"
        return res

    def _candidate_or_fail(self, J, w, tau_prev):
        ok = self._min_norm_candidate(J, w, self.t_ref)
        return self._finish_infeasible(J, w, True, ok, tau_prev)

    # -- general shapes with numpy -----------------------------------------------------------------------------
    def _solve_numpy(self, J, w, tau_prev):
        chk = float(J.sum()) + float(w.sum())
        if chk - chk != 0.0:                       # NaN/inf somewhere
            return self._finish_infeasible(J, w, False, False, tau_prev)
        dof, n = self.dof, self.n_cables
        res = self.result
        tau = res.tau
        try:
            U, S, Vt = np.linalg.svd(J)
        except np.linalg.LinAlgError:
            return self._finish_infeasible(J, w, True, False, tau_prev)
        if not S[-1] > self.null_tol * S[0]:
            return self._candidate_or_fail(J, w, tau_prev)
        p = Vt[:dof].T @ ((U.T @ w) / S)           # pinv(J) w, orthogonal to the null space
        N = Vt[dof:].T                              # (n, r) orthonormal null-space basis
        wn = math.sqrt(float(w @ w))
        if self.redundancy == 1:
            nbar = N[:, 0]
            if nbar[0] < 0.0:
                nbar = -nbar
            ntol = self.null_tol * float(np.abs(nbar).max())
            if not (nbar > ntol).all():
                np.copyto(tau, p)
                return self._finish_infeasible(J, w, True, True, tau_prev)
            kk = (self._ones_tmin - p) / nbar
            i = int(np.argmax(kk))
            np.multiply(nbar, kk[i], out=tau)
            tau += p
            tau[i] = self.t_min
            ok = float(tau.max()) <= self.t_max
        else:
            lam0 = None if self.t_ref is None else N.T @ self.t_ref
            xl = self._project(N, p, lam0)
            if xl is None:
                if lam0 is None:
                    np.copyto(tau, p)
                else:
                    np.matmul(N, lam0, out=tau)
                    tau += p
                return self._finish_infeasible(J, w, True, True, tau_prev)
            tmp = self._tmp
            tmp[:] = xl
            e = J @ tmp
            e -= w
            r = math.sqrt(float(e @ e))
            if not r <= self._res_limit(wn):
                np.copyto(tau, tmp)
                return self._finish_infeasible(J, w, True, True, tau_prev)
            res.residual = r
            return self._finish_ok_list(xl)
        e = J @ tau
        e -= w
        r = math.sqrt(float(e @ e))
        if not (ok and r <= self._res_limit(wn)):
            return self._finish_infeasible(J, w, True, True, tau_prev)
        res.residual = r
        return self._finish_ok()

    def _project(self, N, p, lam0):
        """Goldfarb-Idnani dual active set for  min |lam - lam0|^2  s.t.  t_min <= p + N lam <= t_max.

        Constraint (i, +1): N_i lam >= t_min - p_i; (i, -1): -N_i lam >= p_i - t_max. Plain Python floats
        (r-vectors, at most r active constraints): for r = 2 this beats numpy's per-call overhead several times.
        Returns tau = p + N lam as a list, clipped into the bounds (removing violations <= the 1e-9 relative
        tolerance), or None if the box admits no solution (or after max_iter iterations)."""
        r = self.redundancy
        Nl = N.tolist()
        pl = p.tolist()
        tmin, tmax = self.t_min, self.t_max
        tol = self._bound_tol
        lam = [0.0] * r if lam0 is None else lam0.tolist()
        rng_r = range(r)
        act_a: list[list[float]] = []        # active constraint normals
        act_b: list[float] = []              # their right-hand sides
        act_key: list[int] = []              # i for lower, ~i (negative) for upper
        mult: list[float] = []               # their multipliers (>= 0)
        it = 0
        while True:
            # tensions at lam and the most violated bound
            if r == 2:
                l0, l1 = lam
                tl = [pi + a0 * l0 + a1 * l1 for pi, (a0, a1) in zip(pl, Nl)]
            else:
                tl = [pi + _dot(Ni, lam) for pi, Ni in zip(pl, Nl)]
            worst, q_key = -tol, 0
            i = 0
            for ti in tl:
                v = ti - tmin
                if v < worst:
                    worst, q_key = v, i
                v = tmax - ti
                if v < worst:
                    worst, q_key = v, ~i
                i += 1
            if worst >= -tol:
                break
            if q_key >= 0:
                a = Nl[q_key]
                bq = tmin - pl[q_key]
            else:
                a = [-x for x in Nl[~q_key]]
                bq = pl[~q_key] - tmax
            aa = 0.0
            for x in a:
                aa += x * x
            uq = 0.0
            while True:
                it += 1
                if it > self.max_iter:
                    self.last_iterations = it
                    return None
                k = len(act_a)
                if k:
                    # rr = (Aa Aa^T)^-1 Aa a ; z = a - Aa^T rr
                    G = [[_dot(act_a[i], act_a[j]) for j in range(k)] for i in range(k)]
                    rr = _solve_small(G, [_dot(act_a[i], a) for i in range(k)])
                    if rr is None:
                        self.last_iterations = it
                        return None
                    z = list(a)
                    for i in range(k):
                        ri, ai = rr[i], act_a[i]
                        for j in rng_r:
                            z[j] -= ri * ai[j]
                else:
                    rr = None
                    z = a
                zz = _dot(z, z)
                if zz > 1e-20 * aa and zz > 0.0:
                    t2 = (bq - _dot(a, lam)) / zz
                else:
                    t2 = _INF
                t1, jdrop = _INF, -1
                if rr is not None:
                    for j in range(k):
                        rj = rr[j]
                        if rj > 1e-12:
                            tj = mult[j] / rj
                            if tj < t1:
                                t1, jdrop = tj, j
                if t1 == _INF and t2 == _INF:
                    self.last_iterations = it
                    return None                                 # dual unbounded: primal infeasible
                t = t1 if t1 < t2 else t2
                if t2 != _INF:
                    for j in rng_r:
                        lam[j] += t * z[j]
                if rr is not None:
                    for j in range(k):
                        mult[j] -= t * rr[j]
                uq += t
                if t2 <= t1:
                    act_a.append(a)
                    act_b.append(bq)
                    act_key.append(q_key)
                    mult.append(uq)
                    break
                del act_a[jdrop], act_b[jdrop], act_key[jdrop], mult[jdrop]
        self.last_iterations = it
        return [tmin if ti < tmin else (tmax if ti > tmax else ti) for ti in tl]


def _dot(x, y) -> float:
    s = 0.0
    for i in range(len(x)):
        s += x[i] * y[i]
    return s


def _solve_small(G, rhs):
    """Solve the small dense system G x = rhs (lists) by Gaussian elimination with partial pivoting;
    None if singular."""
    k = len(rhs)
    if k == 1:
        g = G[0][0]
        return [rhs[0] / g] if g != 0.0 else None
    if k == 2:
        (g00, g01), (g10, g11) = G
        det = g00 * g11 - g01 * g10
        if det == 0.0:
            return None
        return [(rhs[0] * g11 - g01 * rhs[1]) / det, (g00 * rhs[1] - g10 * rhs[0]) / det]
    M = [list(G[i]) + [rhs[i]] for i in range(k)]
    for c in range(k):
        piv = max(range(c, k), key=lambda i: abs(M[i][c]))
        if M[piv][c] == 0.0:
            return None
        M[c], M[piv] = M[piv], M[c]
        for i in range(c + 1, k):
            f = M[i][c] / M[c][c]
            if f != 0.0:
                Mi, Mc = M[i], M[c]
                for j in range(c, k + 1):
                    Mi[j] -= f * Mc[j]
    x = [0.0] * k
    for i in range(k - 1, -1, -1):
        s = M[i][k]
        for j in range(i + 1, k):
            s -= M[i][j] * x[j]
        x[i] = s / M[i][i]
    return x


# ---------------------------------------------------------------------------------------------------------------
# OSQP
# ---------------------------------------------------------------------------------------------------------------

class QPSolver(_TensionSolver):
    """OSQP: minimise |tau - tau_ref|^2 s.t. J tau = w, lo <= tau <= hi (bounds and optional per-cycle step).

    Options: ``fallback``, ``residual_tol``, ``active_tol``, ``tau_ref`` (scalar or (n,), default mid tension),
    ``max_step`` (N per cycle, 0/None = off), ``eps`` (OSQP eps_abs = eps_rel, default 1e-7), ``polish``
    (default True), ``max_iter`` (default 4000), ``rho``.
    """

    kind = "qp"

    def __init__(self, dof: int, n_cables: int, t_min: float, t_max: float, *, fallback: str = "last_feasible",
                 residual_tol: float = 1e-6, active_tol: float = 1e-6, tau_ref=None, max_step: float | None = 0.0,
                 eps: float = 1e-7, polish: bool = True, max_iter: int = 4000, rho: float = 0.1):
        super().__init__(dof, n_cables, t_min, t_max, fallback=fallback, residual_tol=residual_tol,
                         active_tol=active_tol)
        import osqp                     # local: keep the closed form importable without OSQP
        import scipy.sparse as sp

        dof, n = self.dof, self.n_cables
        ms = 0.0 if max_step is None else float(max_step)
        if not (ms >= 0.0 and math.isfinite(ms)):
            raise ValueError(f"max_step must be >= 0 (0 = off), got {max_step!r}")
        self.max_step = ms
        self.tau_ref = np.zeros(n)
        self._set_ref_array(tau_ref)
        self._m = dof + n
        # A = [J; I] in CSC with a fixed pattern: column j holds J[:, j] (rows 0..dof-1) then 1 at row dof + j
        nnz_col = dof + 1
        indptr = np.arange(0, n * nnz_col + 1, nnz_col, dtype=np.int64)
        indices = np.empty(n * nnz_col, dtype=np.int64)
        for j in range(n):
            indices[j * nnz_col: j * nnz_col + dof] = np.arange(dof)
            indices[j * nnz_col + dof] = dof + j
        self._Ax = np.ones(n * nnz_col)
        self._Ax_J = self._Ax.reshape(n, nnz_col)[:, :dof]      # view: Ax_J[j, i] = J[i, j]
        self._Ax_J[:] = 1.0                                      # a harmless non-singular placeholder
        A = sp.csc_matrix((self._Ax.copy(), indices, indptr), shape=(self._m, n))
        P = sp.csc_matrix(sp.identity(n, format="csc"))
        self._q = -self.tau_ref
        self._l = np.empty(self._m)
        self._u = np.empty(self._m)
        self._l[:dof] = 0.0
        self._u[:dof] = 0.0
        self._l[dof:] = self.t_min
        self._u[dof:] = self.t_max
        self._lo = self._l[dof:]                                 # views: the effective per-cable box
        self._hi = self._u[dof:]
        self._prob = osqp.OSQP()
        self._prob.setup(P, self._q.copy(), A, self._l.copy(), self._u.copy(), verbose=False,
                         eps_abs=float(eps), eps_rel=float(eps), polishing=bool(polish), max_iter=int(max_iter),
                         rho=float(rho), warm_starting=True)
        self._S = self._prob._solver if hasattr(self._prob, "_solver") else None
        SS = osqp.SolverStatus
        self._ok_status = (int(SS.OSQP_SOLVED), int(SS.OSQP_SOLVED_INACCURATE))
        self._y0 = np.zeros(self._m)
        self._box_default = True                # lo/hi currently hold [t_min, t_max]
        self._tmin_list = [self.t_min] * n
        self._tmax_list = [self.t_max] * n
        self.last_osqp_status = 0           # diagnostics of the last solve
        self.last_iterations = 0

    # -- public ------------------------------------------------------------------------------------------------
    def set_tau_ref(self, tau_ref) -> None:
        """Change the reference tension (not for the hot path: one OSQP vector update)."""
        self._set_ref_array(tau_ref)
        np.negative(self.tau_ref, out=self._q)
        self._prob.update(q=self._q)

    def reset(self) -> None:
        super().reset()
        self._warm_start_ref()

    def solve(self, J, w, tau_prev=None) -> TensionResult:
        """Distribute w over the cables. Returns ``self.result`` (overwritten by the next call)."""
        J, w = self._inputs(J, w)
        dof = self.dof
        jsum = float(J.sum()) + float(w.sum())
        if jsum - jsum != 0.0:
            return self._finish_infeasible(J, w, False, False, tau_prev)
        # per-cable box: [t_min, t_max] intersected with the step limit around tau_prev
        lo, hi = self._lo, self._hi
        box_step = False
        if self.max_step > 0.0:
            tp = None
            if tau_prev is not None:
                tp = tau_prev if type(tau_prev) is np.ndarray else np.asarray(tau_prev, dtype=float)
                if tp.shape != (self.n_cables,):
                    raise ValueError(f"tau_prev must have shape ({self.n_cables},), got {tp.shape}")
                s = float(tp.sum())
                if s - s != 0.0:                 # non-finite tau_prev: ignored, as if None
                    tp = self._last_out if self._have_out else None
            elif self._have_out:
                tp = self._last_out
            if tp is not None:
                tmp = self._tmp
                np.clip(tp, self.t_min, self.t_max, out=tmp)
                np.subtract(tmp, self.max_step, out=lo)
                np.maximum(lo, self.t_min, out=lo)
                np.add(tmp, self.max_step, out=hi)
                np.minimum(hi, self.t_max, out=hi)
                box_step = True
        if box_step:
            self._box_default = False
        elif not self._box_default:
            lo.fill(self.t_min)
            hi.fill(self.t_max)
            self._box_default = True
        self._Ax_J[:] = J.T
        self._l[:dof] = w
        self._u[:dof] = w
        S = self._S
        if S is not None:
            e1 = S.update_data_mat(None, None, self._Ax, None)
            e2 = S.update_data_vec(None, self._l, self._u)
            if e1 or e2:
                return self._qp_failed(J, w, tau_prev, box_step, None)
            S.solve()
            info = S.info
            status = info.status_val
            self.last_iterations = info.iter
            x = S.solution.x
        else:                                    # public API (slower: builds a namespace per solve)
            self._prob.update(Ax=self._Ax, l=self._l, u=self._u)
            out = self._prob.solve(raise_error=False)
            status = out.info.status_val
            self.last_iterations = out.info.iter
            x = out.x
        self.last_osqp_status = int(status)
        if status not in self._ok_status:
            return self._qp_failed(J, w, tau_prev, box_step, None)
        # own checks, in plain floats (n is small): bounds (violations <= 1e-9 relative are clipped), residual
        bt = self._bound_tol
        xl = x.tolist()
        if box_step:
            lol, hil = lo.tolist(), hi.tolist()
        else:
            lol, hil = self._tmin_list, self._tmax_list
        for i in range(self.n_cables):
            xi, a, b = xl[i], lol[i], hil[i]
            if xi < a:
                if not xi >= a - bt:               # also catches NaN
                    return self._qp_failed(J, w, tau_prev, box_step, x)
                xl[i] = a
            elif xi > b:
                if not xi <= b + bt:
                    return self._qp_failed(J, w, tau_prev, box_step, x)
                xl[i] = b
        tau = self._tmp
        tau[:] = xl
        e = self._tmp_w
        np.matmul(J, tau, out=e)
        e -= w
        r = math.sqrt(float(e @ e))
        if not r <= self._res_limit(math.sqrt(float(w @ w))):
            return self._qp_failed(J, w, tau_prev, box_step, x)
        self.result.residual = r
        return self._finish_ok_list(xl)

    # -- internals ---------------------------------------------------------------------------------------------
    def _set_ref_array(self, tau_ref):
        if tau_ref is None:
            tau_ref = 0.5 * (self.t_min + self.t_max)
        ref = np.broadcast_to(np.asarray(tau_ref, dtype=float), (self.n_cables,))
        if not np.isfinite(ref).all():
            raise ValueError("tau_ref must be finite")
        np.copyto(self.tau_ref, ref)

    def _warm_start_ref(self):
        x0 = np.clip(self.tau_ref, self.t_min, self.t_max)
        if self._S is not None:
            self._S.warm_start(x0, self._y0)
        else:
            self._prob.warm_start(x=x0, y=self._y0)

    def _qp_failed(self, J, w, tau_prev, box_step, x):
        res = self.result
        if x is not None and np.isfinite(x).all():
            np.copyto(res.tau, x)
            have = True
        else:
            have = self._min_norm_candidate(J, w, self.tau_ref)
        # the iterate after a failure is a poor warm start: restart the next solve from tau_ref
        self._warm_start_ref()
        lo, hi = (self._lo, self._hi) if box_step else (None, None)
        return self._finish_infeasible(J, w, True, have, tau_prev, lo, hi)


# ---------------------------------------------------------------------------------------------------------------

def make_solver(kind: str, dof: int, n: int, t_min: float, t_max: float, **opts) -> _TensionSolver:
    """Build a tension solver: ``kind`` in {"closed_form", "qp"}; ``opts`` go to the solver's constructor
    (``fallback``, ``residual_tol``, ``active_tol``, and per kind: closed form ``null_tol``, ``t_ref``,
    ``max_iter``; QP ``tau_ref``, ``max_step``, ``eps``, ``polish``, ``max_iter``, ``rho``)."""
    if kind == "closed_form":
        return ClosedFormSolver(dof, n, t_min, t_max, **opts)
    if kind == "qp":
        return QPSolver(dof, n, t_min, t_max, **opts)
    raise ValueError(f"unknown tension solver kind {kind!r}; expected one of {SOLVER_KINDS}")
