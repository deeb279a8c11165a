"""The closed-form tension distribution, paper eq. 25: tau = pinv(J) w + kappa nbar.

* r = n - dof = 1: nbar spans the 1-D null space of J, oriented to be positive; if its entries are not all of one
  strict sign the pose is not wrench-closure and the wrench is reported infeasible. kappa is the smallest value
  giving tau >= t_min, i.e. min(tau) == t_min exactly (the minimum-tension solution); the wrench is feasible iff
  then max(tau) <= t_max (for r = 1 this test is exact: raising kappa raises every tension).
* r > 1 (e.g. spatial 6 x 8): minimum-norm tensions, minimise |tau - t_ref|^2 (t_ref = 0 by default, i.e.
  |tau|^2) s.t. J tau = w, t_min <= tau <= t_max, by the dual active set of `active_set.project` on the
  null-space coordinates. Both bounds are constraints, so "infeasible" means no tension in the box realises w.

Reference and kernels side by side: `ClosedFormSolver.solve_reference` is the numpy form (one SVD of J: p =
pinv(J) w and an orthonormal null-space basis), used for a null space of more than two dimensions;
`ClosedFormSolver._solve_3x4` is the planar 4-cable kernel in Python floats (signed minors and Cramer's rule
instead of the SVD); `ClosedFormSolver._solve_null` the kernel of every other shape with r = 1 or 2 (the spatial
6 x 8), in Python floats (Gaussian elimination on J instead of the SVD, the r = 2 active set `project2`).
tests/test_kernels.py checks that each agrees with the reference.
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_rt.control.tension.active_set import project, project2
from cdpr_rt.control.tension.base import TensionSolverBase
from cdpr_rt.control.tension.nullspace import GROWTH_LIMIT, LuNullSpace, orthonormal2
from cdpr_rt.control.tension.result import TensionResult


class ClosedFormSolver(TensionSolverBase):
    """Paper eq. 25, tau = pinv(J) w + kappa nbar, min(tau) = t_min (r = 1); minimum-norm active set (r > 1).

    Options: ``fallback``, ``residual_tol`` (relative equality tolerance, default 1e-6), ``active_tol`` (N),
    ``null_tol`` (r = 1: |nbar_i| <= null_tol * max|nbar| counts as a sign change, i.e. no wrench closure;
    also the relative rank threshold), ``t_ref`` (r > 1: minimise |tau - t_ref|^2; default None = |tau|^2),
    ``max_iter`` (r > 1 active-set iterations, default 10 * (2 n + r)).
    """

    kind = "closed_form"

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
        null_tol: float = 1e-9,
        t_ref=None,
        max_iter: int | None = None,
    ):
        super().__init__(
            dof, n_cables, t_min, t_max, fallback=fallback, residual_tol=residual_tol, active_tol=active_tol
        )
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
        self._kernel_3x4 = self.dof == 3 and n == 4
        self._kernel_null = not self._kernel_3x4 and r in (1, 2)
        self._null = LuNullSpace(self.dof, n)
        self._nbar = np.zeros(n)
        self._ones_tmin = np.full(n, self.t_min)
        self.last_iterations = 0  # active-set iterations of the last r > 1 solve (diagnostic; 0: warm start held)
        self._active2 = ()  # r = 2: the active bounds of the last solve, the warm start of the next
        self.kernel_handoffs = 0  # solves the kernel _solve_null handed to the reference (singular A; diagnostic)

    # -- public -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        self._active2 = ()

    def solve(self, J, w, tau_prev=None) -> TensionResult:
        """Distribute w over the cables. Returns ``self.result`` (overwritten by the next call). A 3 x 4 J runs
        the kernel :meth:`_solve_3x4`, other shapes with a 1- or 2-D null space (the spatial 6 x 8) the kernel
        :meth:`_solve_null`, every other shape :meth:`solve_reference`."""
        if self._kernel_3x4:
            J, w = self._inputs(J, w)
            return self._solve_3x4(J, w, tau_prev)
        if self._kernel_null:
            J, w = self._inputs(J, w)
            return self._solve_null(J, w, tau_prev)
        return self.solve_reference(J, w, tau_prev)

    # -- reference: one SVD (eq. 25), any shape -----------------------------------------------------------------
    def solve_reference(self, J, w, tau_prev=None) -> TensionResult:
        """Eq. 25 with numpy: one SVD of J gives p = pinv(J) w and the null-space basis N. r = 1: tau = p + kappa
        nbar with min(tau) = t_min; r > 1: the minimum-norm tensions by the active set. The reference of the
        3 x 4 kernel and the solver of every other shape."""
        J, w = self._inputs(J, w)
        chk = float(J.sum()) + float(w.sum())
        if chk - chk != 0.0:  # NaN/inf somewhere
            return self._finish_infeasible(J, w, False, False, tau_prev)
        dof = self.dof
        res = self.result
        tau = res.tau
        try:
            U, S, Vt = np.linalg.svd(J)
        except np.linalg.LinAlgError:
            return self._finish_infeasible(J, w, True, False, tau_prev)
        if not S[-1] > self.null_tol * S[0]:
            return self._candidate_or_fail(J, w, tau_prev)
        p = Vt[:dof].T @ ((U.T @ w) / S)  # pinv(J) w, orthogonal to the null space
        N = Vt[dof:].T  # (n, r) orthonormal null-space basis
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
            xl, self.last_iterations = project(N, p, lam0, self.t_min, self.t_max, self._bound_tol, self.max_iter)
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
            res.tau[:] = xl
            return self._finish_ok()
        e = J @ tau
        e -= w
        r = math.sqrt(float(e @ e))
        if not (ok and r <= self._res_limit(wn)):
            return self._finish_infeasible(J, w, True, True, tau_prev)
        res.residual = r
        return self._finish_ok()

    # -- kernel: r = 1 or 2, any dof (reference: solve_reference) --------------------------------------------
    def _solve_null(self, J, w, tau_prev):
        """:meth:`solve_reference` for a null space of dimension r = 1 or 2 (the spatial 6 x 8 robot: r = 2)
        without the SVD: the null space and p = pinv(J) w from one LU solve and Gram-Schmidt (`nullspace`),
        then the steps of the reference in Python floats: r = 1 kappa with min(tau) = t_min, r = 2 the active
        set `project2`, warm-started from the active bounds of the last solve (between two control cycles they
        rarely change; the start is taken only where it is provably optimal). A singular or badly conditioned
        A hands the solve to the reference, which also judges the rank of J (counted in ``kernel_handoffs``).
        tests/test_kernels.py ties the two."""
        r = self.redundancy
        Xl = self._null.solve(J, w)
        if Xl is None:
            if not self._null.finite:  # NaN/inf somewhere
                return self._finish_infeasible(J, w, False, False, tau_prev)
            self.kernel_handoffs += 1
            return self.solve_reference(J, w, tau_prev)
        sqrt = math.sqrt
        res = self.result
        tau = res.tau
        wn = sqrt(sum([x * x for x in w.tolist()]))
        if r == 1:
            g00 = 1.0
            h0 = 0.0
            for x0, xw in Xl:
                g00 += x0 * x0
                h0 -= x0 * xw
            if not g00 <= GROWTH_LIMIT * GROWTH_LIMIT:  # |A^-1 B| too large, or NaN
                self.kernel_handoffs += 1
                return self.solve_reference(J, w, tau_prev)
            l00 = sqrt(g00)
            c1 = h0 / l00  # N^T x
            sg = -1.0 if Xl[0][0] > 0.0 else 1.0  # orient nbar[0] >= 0, as the reference
            nb = [-sg * x0 / l00 for x0, _ in Xl]
            nb.append(sg / l00)
            c1 *= sg
            p = [xw - c1 * b for (_, xw), b in zip(Xl, nb)]
            p.append(-c1 * nb[-1])  # pinv(J) w
            ntol = self.null_tol * max(map(abs, nb))
            if not min(nb) > ntol:
                tau[:] = p
                return self._finish_infeasible(J, w, True, True, tau_prev)
            tmin = self.t_min
            kk = [(tmin - a) / b for a, b in zip(p, nb)]
            kap = max(kk)
            i = kk.index(kap)
            tl = [a + kap * b for a, b in zip(p, nb)]
            tl[i] = tmin
            tau[:] = tl
            resid = self._residual(J, w)
            if not (max(tl) <= self.t_max and resid <= self._res_limit(wn)):
                return self._finish_infeasible(J, w, True, True, tau_prev)
            res.residual = resid
            return self._finish_ok()
        got = orthonormal2(Xl)
        if got is None:
            self.kernel_handoffs += 1
            return self.solve_reference(J, w, tau_prev)
        Nl, p = got
        tr = self.t_ref
        if tr is None:
            lam0 = None
        else:
            l0 = l1 = 0.0
            for (a, b), t in zip(Nl, tr.tolist()):
                l0 += a * t
                l1 += b * t
            lam0 = (l0, l1)
        xl, self.last_iterations, self._active2 = project2(
            Nl, p, lam0, self.t_min, self.t_max, self._bound_tol, self.max_iter, self._active2
        )
        if xl is None:
            if lam0 is None:
                tau[:] = p
            else:
                l0, l1 = lam0
                tau[:] = [pi + a * l0 + b * l1 for pi, (a, b) in zip(p, Nl)]
            return self._finish_infeasible(J, w, True, True, tau_prev)
        tau[:] = xl
        resid = self._residual(J, w)
        if not resid <= self._res_limit(wn):
            return self._finish_infeasible(J, w, True, True, tau_prev)
        res.residual = resid
        return self._finish_ok()

    def _residual(self, J, w) -> float:
        """|J tau - w| for tau = self.result.tau."""
        e = self._tmp_w
        np.matmul(J, self.result.tau, out=e)
        e -= w
        return math.sqrt(float(e @ e))

    # -- kernel: 3 x 4 in plain floats (reference: solve_reference) ------------------------------------------
    def _solve_3x4(self, J, w, tau_prev):
        """The r = 1 solution of :meth:`solve_reference` for a 3 x 4 J in Python floats: nbar is the generalized
        cross product of the rows of J (signed 3x3 minors), the particular solution Cramer's rule on the
        best-conditioned 3x3 column subset (any particular solution gives the same line p + R nbar, so the
        result equals pinv(J) w + kappa nbar). tests/test_kernels.py ties the two."""
        (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3) = J.tolist()
        w0, w1, w2 = w.tolist()
        s = a0 + a1 + a2 + a3 + b0 + b1 + b2 + b3 + c0 + c1 + c2 + c3 + w0 + w1 + w2
        if s - s != 0.0:  # NaN or inf somewhere (sum of finite values is finite)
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
        if not nmax > self.null_tol * ra * rb * rc:  # rank-deficient J (Hadamard bound scale)
            return self._candidate_or_fail(J, w, tau_prev)
        # particular solution: Cramer on the 3 columns with the largest minor, the dropped column's entry 0
        # (det of columns (x, y, z) of [J | w] expanded along row a with the minors of rows b, c)
        # det(cols x, y, z) = a_x m_yz - a_y m_xz + a_z m_xy with m_xy = b_x c_y - b_y c_x; for the column w:
        # mw_j = m_jw = b_j w2 - w1 c_j (so m_wj = -mw_j)
        mw0 = b0 * w2 - w1 * c0
        mw1 = b1 * w2 - w1 * c1
        mw2 = b2 * w2 - w1 * c2
        mw3 = b3 * w2 - w1 * c3
        if nmax == an3:  # columns 0, 1, 2 ; D = det(0,1,2) = -n3
            D = -n3
            x0 = (w0 * m12 - a1 * (-mw2) + a2 * (-mw1)) / D  # det(w,1,2)
            x1 = (a0 * (-mw2) - w0 * m02 + a2 * mw0) / D  # det(0,w,2)
            x2 = (a0 * mw1 - a1 * mw0 + w0 * m01) / D  # det(0,1,w)
            x3 = 0.0
        elif nmax == an2:  # columns 0, 1, 3 ; D = det(0,1,3) = n2
            D = n2
            x0 = (w0 * m13 - a1 * (-mw3) + a3 * (-mw1)) / D
            x1 = (a0 * (-mw3) - w0 * m03 + a3 * mw0) / D
            x3 = (a0 * mw1 - a1 * mw0 + w0 * m01) / D
            x2 = 0.0
        elif nmax == an1:  # columns 0, 2, 3 ; D = det(0,2,3) = -n1
            D = -n1
            x0 = (w0 * m23 - a2 * (-mw3) + a3 * (-mw2)) / D
            x2 = (a0 * (-mw3) - w0 * m03 + a3 * mw0) / D
            x3 = (a0 * mw2 - a2 * mw0 + w0 * m02) / D
            x1 = 0.0
        else:  # columns 1, 2, 3 ; D = det(1,2,3) = n0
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
