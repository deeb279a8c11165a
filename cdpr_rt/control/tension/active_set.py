"""Minimum-norm tensions for r = n - dof > 1: the Euclidean projection onto the tension polytope.

With tau = p + N lam (p = pinv(J) w, N an orthonormal null-space basis, n x r) the problem
min |tau - t_ref|^2 s.t. J tau = w, t_min <= tau <= t_max is the projection of lam0 = N^T t_ref onto
{lam : t_min - p <= N lam <= t_max - p}. `project` solves it exactly by the Goldfarb-Idnani dual active-set
method (identity Hessian): it starts at the unconstrained optimum, adds the most violated bound and drops
constraints whose multiplier would turn negative; finite, deterministic, and it proves infeasibility when the
dual step is unbounded. The r-vectors are small (r = 2 for the spatial 8-cable robot), so the method runs in
Python floats.
"""

from __future__ import annotations

from cdpr_rt.control.tension.result import _INF


def project(N, p, lam0, t_min: float, t_max: float, tol: float, max_iter: int):
    """Goldfarb-Idnani dual active set for  min |lam - lam0|^2  s.t.  t_min <= p + N lam <= t_max.

    Constraint (i, +1): N_i lam >= t_min - p_i; (i, -1): -N_i lam >= p_i - t_max. ``N`` (n, r) and ``p`` (n,)
    numpy arrays, ``lam0`` (r,) or None (= 0), ``tol`` the allowed bound violation (N).
    Returns (tau, iterations): tau = p + N lam as a list, clipped into the bounds (removing violations <= tol),
    or None if the box admits no solution (or after max_iter iterations)."""
    r = N.shape[1]
    Nl = N.tolist()
    pl = p.tolist()
    tmin, tmax = t_min, t_max
    lam = [0.0] * r if lam0 is None else lam0.tolist()
    rng_r = range(r)
    act_a: list[list[float]] = []  # active constraint normals
    act_b: list[float] = []  # their right-hand sides
    act_key: list[int] = []  # i for lower, ~i (negative) for upper
    mult: list[float] = []  # their multipliers (>= 0)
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
            if it > max_iter:
                return None, it
            k = len(act_a)
            if k:
                # rr = (Aa Aa^T)^-1 Aa a ; z = a - Aa^T rr
                G = [[_dot(act_a[i], act_a[j]) for j in range(k)] for i in range(k)]
                rr = _solve_small(G, [_dot(act_a[i], a) for i in range(k)])
                if rr is None:
                    return None, it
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
                return None, it  # dual unbounded: primal infeasible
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
    return [tmin if ti < tmin else (tmax if ti > tmax else ti) for ti in tl], it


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
