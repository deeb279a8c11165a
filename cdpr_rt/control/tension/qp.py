"""Tension distribution by OSQP: minimise |tau - tau_ref|^2 s.t. J tau = w, lo <= tau <= hi.

lo/hi are [t_min, t_max] intersected, when ``max_step`` > 0, with [tau_prev - max_step, tau_prev + max_step]
(tau_prev first clipped into [t_min, t_max] so the box is never empty; tau_prev=None, or a non-finite one, uses
the solver's previous output; on the first solve after construction/reset there is no step limit). tau_ref
defaults to the mid tension (t_min + t_max) / 2. The problem is set up once with A = [J; I] (fixed CSC pattern: a
dense dof x n block plus the identity rows); each cycle only updates A's values and l/u, warm-started from the
previous solution, with eps 1e-7 and solution polishing. OSQP's status is checked and so are the residual and
the bounds, independently of OSQP.

Each solve talks to OSQP's extension object (``OSQP._solver``) directly; the public ``update``/``solve`` API,
used when that attribute is missing, is its reference (tests/test_kernels.py checks they agree).

Kernel for a 2-D null space (the spatial 6 x 8): `QPSolver._solve_reduced` solves the same QP over tau = p + N lam
(p = pinv(J) w, N orthonormal, from `nullspace`), 2 variables and n bounds instead of n variables and dof + n
rows; `QPSolver.solve_reference` is the full QP above, and tests/test_kernels.py ties the two.
"""

from __future__ import annotations

import math

import numpy as np
import osqp
import scipy.sparse as sp

from cdpr_rt.control.tension.base import TensionSolverBase
from cdpr_rt.control.tension.nullspace import LuNullSpace, orthonormal2
from cdpr_rt.control.tension.result import TensionResult


class QPSolver(TensionSolverBase):
    """OSQP: minimise |tau - tau_ref|^2 s.t. J tau = w, lo <= tau <= hi (bounds and optional per-cycle step).

    Options: ``fallback``, ``residual_tol``, ``active_tol``, ``tau_ref`` (scalar or (n,), default mid tension),
    ``max_step`` (N per cycle, 0/None = off), ``eps`` (OSQP eps_abs = eps_rel, default 1e-7), ``polish``
    (default True), ``max_iter`` (default 4000), ``rho``.
    """

    kind = "qp"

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
        tau_ref=None,
        max_step: float | None = 0.0,
        eps: float = 1e-7,
        polish: bool = True,
        max_iter: int = 4000,
        rho: float = 0.1,
    ):
        super().__init__(
            dof, n_cables, t_min, t_max, fallback=fallback, residual_tol=residual_tol, active_tol=active_tol
        )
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
            indices[j * nnz_col : j * nnz_col + dof] = np.arange(dof)
            indices[j * nnz_col + dof] = dof + j
        self._Ax = np.ones(n * nnz_col)
        self._Ax_J = self._Ax.reshape(n, nnz_col)[:, :dof]  # view: Ax_J[j, i] = J[i, j]
        self._Ax_J[:] = 1.0  # a harmless non-singular placeholder
        A = sp.csc_matrix((self._Ax.copy(), indices, indptr), shape=(self._m, n))
        P = sp.csc_matrix(sp.identity(n, format="csc"))
        self._q = -self.tau_ref
        self._l = np.empty(self._m)
        self._u = np.empty(self._m)
        self._l[:dof] = 0.0
        self._u[:dof] = 0.0
        self._l[dof:] = self.t_min
        self._u[dof:] = self.t_max
        self._lo = self._l[dof:]  # views: the effective per-cable box
        self._hi = self._u[dof:]
        self._prob = osqp.OSQP()
        self._prob.setup(
            P,
            self._q.copy(),
            A,
            self._l.copy(),
            self._u.copy(),
            verbose=False,
            eps_abs=float(eps),
            eps_rel=float(eps),
            polishing=bool(polish),
            max_iter=int(max_iter),
            rho=float(rho),
            warm_starting=True,
        )
        self._S = self._prob._solver if hasattr(self._prob, "_solver") else None
        SS = osqp.SolverStatus
        self._ok_status = (int(SS.OSQP_SOLVED), int(SS.OSQP_SOLVED_INACCURATE))
        self._y0 = np.zeros(self._m)
        self._box_default = True  # lo/hi currently hold [t_min, t_max]
        self._tmin_list = [self.t_min] * n
        self._tmax_list = [self.t_max] * n
        self.last_osqp_status = 0  # diagnostics of the last solve
        self.last_iterations = 0
        self.kernel_handoffs = 0  # solves the kernel _solve_reduced handed to the reference (diagnostic)
        self._R = None
        if self.redundancy == 2 and self._S is not None:
            self._setup_reduced(float(eps), bool(polish), int(max_iter), float(rho))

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
        """Distribute w over the cables. Returns ``self.result`` (overwritten by the next call). A 2-D null
        space (the spatial 6 x 8) runs the kernel :meth:`_solve_reduced`, every other shape
        :meth:`solve_reference`."""
        if self._R is not None:
            return self._solve_reduced(J, w, tau_prev)
        return self.solve_reference(J, w, tau_prev)

    def solve_reference(self, J, w, tau_prev=None) -> TensionResult:
        """The QP in tension coordinates, A = [J; I]: the reference of :meth:`_solve_reduced` and the solver
        of every shape but r = 2."""
        J, w = self._inputs(J, w)
        dof = self.dof
        jsum = float(J.sum()) + float(w.sum())
        if jsum - jsum != 0.0:
            return self._finish_infeasible(J, w, False, False, tau_prev)
        box_step = self._set_box(tau_prev)
        lo, hi = self._lo, self._hi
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
        else:  # public API (builds a namespace per solve)
            self._prob.update(Ax=self._Ax, l=self._l, u=self._u)
            out = self._prob.solve(raise_error=False)
            status = out.info.status_val
            self.last_iterations = out.info.iter
            x = out.x
        self.last_osqp_status = int(status)
        if status not in self._ok_status:
            return self._qp_failed(J, w, tau_prev, box_step, None)
        # own checks (_accept): bounds (violations <= 1e-9 relative are clipped), residual
        xl = x.tolist()
        if box_step:
            lol, hil = lo.tolist(), hi.tolist()
        else:
            lol, hil = self._tmin_list, self._tmax_list
        return self._accept(xl, lol, hil, J, w, tau_prev, box_step, x)

    # -- kernel: r = 2, the same QP in null-space coordinates (reference: solve_reference) ---------------------
    def _setup_reduced(self, eps: float, polish: bool, max_iter: int, rho: float) -> None:
        """OSQP problem of :meth:`_solve_reduced`: variables (lam0, lam1, s), P = I, rows N lam in [lo - p,
        hi - p] and the pinned row s = 0 with q_s = -1. The pinned row is always active, so OSQP's polish step
        (which makes the answer exact) always runs; without an active row it would print a notice instead. The
        stopping test (eps as for the full QP) is checked every 5 iterations instead of every 25."""
        n = self.n_cables
        indptr = np.array([0, n, 2 * n, 2 * n + 1], dtype=np.int64)
        indices = np.concatenate([np.arange(n), np.arange(n), [n]]).astype(np.int64)
        self._Rx = np.ones(2 * n + 1)
        self._Rx[n : 2 * n] = -1.0  # placeholder values; the pattern is what counts
        A = sp.csc_matrix((self._Rx.copy(), indices, indptr), shape=(n + 1, 3))
        P = sp.csc_matrix(sp.identity(3, format="csc"))
        self._Rq = np.array([0.0, 0.0, -1.0])
        self._Rl = np.zeros(n + 1)
        self._Ru = np.zeros(n + 1)
        self._Rl[:n] = self.t_min
        self._Ru[:n] = self.t_max
        prob = osqp.OSQP()
        prob.setup(
            P,
            self._Rq.copy(),
            A,
            self._Rl.copy(),
            self._Ru.copy(),
            verbose=False,
            eps_abs=eps,
            eps_rel=eps,
            polishing=polish,
            max_iter=max_iter,
            rho=rho,
            warm_starting=True,
            check_termination=5,  # warm-started, the small problem meets eps within a few iterations
        )
        self._R_prob = prob
        self._R = prob._solver
        self._R_x0 = np.zeros(3)
        self._R_y0 = np.zeros(n + 1)
        self._null = LuNullSpace(self.dof, n)

    def _solve_reduced(self, J, w, tau_prev) -> TensionResult:
        """:meth:`solve_reference` for r = 2 in the null-space coordinates lam of tau = p + N lam (p = pinv(J) w,
        N orthonormal, from `nullspace`): minimise |lam - N^T (tau_ref - p)|^2 s.t. lo - p <= N lam <= hi - p,
        the same QP without its equality rows (2 variables and n bounds instead of n variables and dof + n
        rows), so OSQP's factorisation and iterations are smaller and J tau = w holds to rounding. The same
        checks of the bounds and the residual follow. A singular or badly conditioned A hands the solve to the
        reference (counted in ``kernel_handoffs``). tests/test_kernels.py ties the two."""
        J, w = self._inputs(J, w)
        Xl = self._null.solve(J, w)
        if Xl is None and not self._null.finite:
            return self._finish_infeasible(J, w, False, False, tau_prev)
        got = None if Xl is None else orthonormal2(Xl)
        if got is None:
            self.kernel_handoffs += 1
            return self.solve_reference(J, w, tau_prev)
        Nl, p = got
        box_step = self._set_box(tau_prev)
        if box_step:
            lol, hil = self._lo.tolist(), self._hi.tolist()
        else:
            lol, hil = self._tmin_list, self._tmax_list
        r0 = r1 = 0.0
        for (a, b), t, pi in zip(Nl, self._ref_list, p):
            d = t - pi
            r0 += a * d
            r1 += b * d
        n = self.n_cables
        Rx, Rq = self._Rx, self._Rq
        Rx[:n] = [a for a, _ in Nl]
        Rx[n : 2 * n] = [b for _, b in Nl]
        Rq[0] = -r0
        Rq[1] = -r1
        self._Rl[:n] = [a - pi for a, pi in zip(lol, p)]
        self._Ru[:n] = [b - pi for b, pi in zip(hil, p)]
        R = self._R
        e1 = R.update_data_mat(None, None, Rx, None)
        e2 = R.update_data_vec(Rq, self._Rl, self._Ru)
        if e1 or e2:
            return self._qp_failed(J, w, tau_prev, box_step, None)
        R.solve()
        info = R.info
        status = info.status_val
        self.last_iterations = info.iter
        self.last_osqp_status = int(status)
        if status not in self._ok_status:
            return self._qp_failed(J, w, tau_prev, box_step, None)
        l0, l1, _ = R.solution.x.tolist()
        xl = [pi + a * l0 + b * l1 for pi, (a, b) in zip(p, Nl)]
        return self._accept(xl, lol, hil, J, w, tau_prev, box_step, None)

    # -- internals ---------------------------------------------------------------------------------------------
    def _set_box(self, tau_prev) -> bool:
        """lo/hi <- [t_min, t_max] intersected with the step limit around tau_prev; True if the limit applies."""
        lo, hi = self._lo, self._hi
        box_step = False
        if self.max_step > 0.0:
            tp = None
            if tau_prev is not None:
                tp = tau_prev if type(tau_prev) is np.ndarray else np.asarray(tau_prev, dtype=float)
                if tp.shape != (self.n_cables,):
                    raise ValueError(f"tau_prev must have shape ({self.n_cables},), got {tp.shape}")
                s = float(tp.sum())
                if s - s != 0.0:  # non-finite tau_prev: ignored, as if None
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
        return box_step

    def _set_ref_array(self, tau_ref):
        if tau_ref is None:
            tau_ref = 0.5 * (self.t_min + self.t_max)
        ref = np.broadcast_to(np.asarray(tau_ref, dtype=float), (self.n_cables,))
        if not np.isfinite(ref).all():
            raise ValueError("tau_ref must be finite")
        np.copyto(self.tau_ref, ref)
        self._ref_list = self.tau_ref.tolist()

    def _warm_start_ref(self):
        x0 = np.clip(self.tau_ref, self.t_min, self.t_max)
        if getattr(self, "_R", None) is not None:
            self._R.warm_start(self._R_x0, self._R_y0)
        if self._S is not None:
            self._S.warm_start(x0, self._y0)
        else:
            self._prob.warm_start(x=x0, y=self._y0)

    def _accept(self, xl, lol, hil, J, w, tau_prev, box_step, raw):
        """The QP's tensions ``xl`` (a list) checked in plain floats (n is small): each within [lol, hil] (a
        violation of at most the bound tolerance is clipped; NaN fails), and the wrench residual within its
        limit; then the result. A failure hands ``raw`` (the solver's own answer; None: ``xl`` as it stands)
        to :meth:`_qp_failed`."""
        bt = self._bound_tol
        for i in range(len(xl)):
            xi, a, b = xl[i], lol[i], hil[i]
            if xi < a:
                if not xi >= a - bt:  # also catches NaN
                    return self._qp_failed(J, w, tau_prev, box_step, np.array(xl) if raw is None else raw)
                xl[i] = a
            elif xi > b:
                if not xi <= b + bt:
                    return self._qp_failed(J, w, tau_prev, box_step, np.array(xl) if raw is None else raw)
                xl[i] = b
        tau = self._tmp
        tau[:] = xl
        e = self._tmp_w
        np.matmul(J, tau, out=e)
        e -= w
        r = math.sqrt(float(e @ e))
        if not r <= self._res_limit(math.sqrt(float(w @ w))):
            return self._qp_failed(J, w, tau_prev, box_step, tau if raw is None else raw)
        self.result.residual = r
        self.result.tau[:] = xl
        return self._finish_ok()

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
