"""Minimum-norm tensions for r = n - dof > 1: the Euclidean projection onto the tension polytope.

With tau = p + N lam (p = pinv(J) w, N an orthonormal null-space basis, n x r) the problem
min |tau - t_ref|^2 s.t. J tau = w, t_min <= tau <= t_max is the projection of lam0 = N^T t_ref onto
{lam : t_min - p <= N lam <= t_max - p}. `project` solves it exactly by the Goldfarb-Idnani dual active-set
method (identity Hessian): it starts at the unconstrained optimum, adds the most violated bound and drops
constraints whose multiplier would turn negative; finite, deterministic, and it proves infeasibility when the
dual step is unbounded. The r-vectors are small (r = 2 for the spatial 8-cable robot), so the method runs in
Python floats; `project2` is its kernel for r = 2 (lists in, unrolled 2 x 2 algebra), beside it.
"""

from __future__ import annotations

import numpy as np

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


def project2(Nl, pl, lam0, t_min: float, t_max: float, tol: float, max_iter: int, warm=()):
    """`project` for r = 2 with Python lists, unrolled: ``Nl`` the n rows (N_i0, N_i1) of the null-space basis,
    ``pl`` the n entries of p, ``lam0`` a 2-sequence or None. The same iterations, tolerances and result as
    `project` (tests/test_kernels.py ties the two). In two dimensions at most two linearly independent bounds
    are active; if rounding ever asks for a third, the general `project` solves the problem instead.

    ``warm``: the active bounds of an earlier solve (the third item of its result). If they are the optimal
    active set of this problem, which `_warm2` proves by the optimality conditions, the result comes without
    iterating (0 iterations); otherwise the iterations start from scratch. The problem is strictly convex, so
    both routes give the same tensions. Returns (tau as a list or None, iterations, the active bounds: i for
    t_min of cable i, ~i for its t_max)."""
    tmin, tmax = t_min, t_max
    if warm:
        tl = _warm2(Nl, pl, lam0, tmin, tmax, tol, warm)
        if tl is not None:
            return tl, 0, warm
    if lam0 is None:
        l0 = l1 = 0.0
    else:
        l0, l1 = lam0
    # active constraints: normals (x, y), their keys and their multipliers
    act: list[tuple[float, float]] = []
    keys: list[int] = []
    mult: list[float] = []
    it = 0
    while True:
        tl = [pi + a0 * l0 + a1 * l1 for pi, (a0, a1) in zip(pl, Nl)]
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
            ax, ay = Nl[q_key]
            bq = tmin - pl[q_key]
        else:
            ax, ay = Nl[~q_key]
            ax, ay = -ax, -ay
            bq = pl[~q_key] - tmax
        aa = ax * ax + ay * ay
        uq = 0.0
        while True:
            it += 1
            if it > max_iter:
                return None, it, ()
            k = len(act)
            r0 = r1 = 0.0
            if k == 0:
                zx, zy = ax, ay
            elif k == 1:
                (px, py) = act[0]
                g00 = px * px + py * py
                if g00 == 0.0:
                    return None, it, ()
                r0 = (px * ax + py * ay) / g00
                zx, zy = ax - r0 * px, ay - r0 * py
            else:
                (px, py), (qx, qy) = act
                g00 = px * px + py * py
                g01 = px * qx + py * qy
                g11 = qx * qx + qy * qy
                det = g00 * g11 - g01 * g01
                if det == 0.0:
                    return None, it, ()
                b0 = px * ax + py * ay
                b1 = qx * ax + qy * ay
                r0 = (b0 * g11 - g01 * b1) / det
                r1 = (g00 * b1 - g01 * b0) / det
                zx = ax - r0 * px - r1 * qx
                zy = ay - r0 * py - r1 * qy
            zz = zx * zx + zy * zy
            if zz > 1e-20 * aa and zz > 0.0:
                if k == 2:  # a third independent bound: only rounding gets here
                    return _project_general(Nl, pl, lam0, tmin, tmax, tol, max_iter)
                t2 = (bq - (ax * l0 + ay * l1)) / zz
            else:
                t2 = _INF
            t1, jdrop = _INF, -1
            if k >= 1 and r0 > 1e-12:
                t1, jdrop = mult[0] / r0, 0
            if k == 2 and r1 > 1e-12:
                tj = mult[1] / r1
                if tj < t1:
                    t1, jdrop = tj, 1
            if t1 == _INF and t2 == _INF:
                return None, it, ()  # dual unbounded: primal infeasible
            t = t1 if t1 < t2 else t2
            if t2 != _INF:
                l0 += t * zx
                l1 += t * zy
            if k >= 1:
                mult[0] -= t * r0
                if k == 2:
                    mult[1] -= t * r1
            uq += t
            if t2 <= t1:
                act.append((ax, ay))
                keys.append(q_key)
                mult.append(uq)
                break
            del act[jdrop], keys[jdrop], mult[jdrop]
    return [tmin if ti < tmin else (tmax if ti > tmax else ti) for ti in tl], it, tuple(keys)


def _warm2(Nl, pl, lam0, tmin, tmax, tol, keys):
    """The tensions of `project2` if the bounds ``keys`` (one or two) are its optimal active set, else None.

    With the bounds a_j lam >= b_j of ``keys`` held as equalities, lam is the projection of lam0 onto their
    line (one bound) or their intersection (two). It is the optimum iff the multipliers mu of
    lam - lam0 = sum_j mu_j a_j are >= 0 and every other bound holds within ``tol`` (the conditions of
    optimality of min |lam - lam0|^2, exact for this convex problem)."""
    l0, l1 = (0.0, 0.0) if lam0 is None else lam0
    rows = []
    for key in keys:
        if key >= 0:
            ax, ay = Nl[key]
            rows.append((ax, ay, tmin - pl[key]))
        else:
            ax, ay = Nl[~key]
            rows.append((-ax, -ay, pl[~key] - tmax))
    if len(rows) == 1:
        ax, ay, b = rows[0]
        aa = ax * ax + ay * ay
        if not aa > 0.0:
            return None
        mu = (b - (ax * l0 + ay * l1)) / aa
        if not mu >= 0.0:
            return None
        l0 += mu * ax
        l1 += mu * ay
    elif len(rows) == 2:
        (px, py, bp), (qx, qy, bq) = rows
        det = px * qy - py * qx
        if not det * det > 1e-20 * (px * px + py * py) * (qx * qx + qy * qy):  # parallel bounds (or NaN)
            return None
        m0 = (bp * qy - py * bq) / det  # the vertex: [p; q] m = [bp; bq]
        m1 = (px * bq - qx * bp) / det
        d0, d1 = m0 - l0, m1 - l1
        if not ((d0 * qy - qx * d1) / det >= 0.0 and (px * d1 - py * d0) / det >= 0.0):  # [p q] mu = d
            return None
        l0, l1 = m0, m1
    else:
        return None
    lo, hi = tmin - tol, tmax + tol
    tl = [pi + a0 * l0 + a1 * l1 for pi, (a0, a1) in zip(pl, Nl)]
    for ti in tl:
        if not lo <= ti <= hi:
            return None
    return [tmin if ti < tmin else (tmax if ti > tmax else ti) for ti in tl]


def _project_general(Nl, pl, lam0, t_min, t_max, tol, max_iter):
    lam = None if lam0 is None else np.asarray(lam0, dtype=float)
    tl, it = project(np.asarray(Nl, dtype=float), np.asarray(pl, dtype=float), lam, t_min, t_max, tol, max_iter)
    return tl, it, ()
