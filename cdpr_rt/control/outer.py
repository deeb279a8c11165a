"""Bounded adaptive robust outer loop: paper eqs. 17 and 26-29.

    e   = q - q_d                                                                  (14)
    r   = edot + alpha1 Tanh(e)                                                    (17)
    tau0 = Y_d theta_hat - Kp Tanh(e) - Kd Tanh(r) + u                             (26)
    theta_hat_dot = Proj(-Gamma Y_d^T r - sigma1 Gamma theta_hat)                  (27)
    u   = -r delta_hat^2 / (||r|| delta_hat + epsilon)                             (28)
    delta_hat_dot = Proj(gamma ||r|| - sigma2 gamma delta_hat)                     (29)

Signs re-derived from the Lyapunov function (35): with M rdot = -C r - Y_d theta + Ytilde - Td + J tau (20) and
J tau = tau0, the term -r^T Y_d theta_tilde (theta_tilde = theta - theta_hat) is cancelled by
-theta_tilde^T Gamma^-1 theta_hat_dot only for theta_hat_dot = -Gamma Y_d^T r; u must point against r (the PDF
lost the minus sign of (28)). The closed-loop simulation confirms both (tests/test_closed_loop.py).

Every term of tau0 is bounded: |Kp Tanh(e)| <= Kp, |Kd Tanh(r)| <= Kd, |u| <= delta_hat <= delta_max, and
Y_d theta_hat is bounded because theta_hat stays in its projection box and q_d, qd_dot, qd_ddot are bounded:
the bounded-input property of the paper, whatever the size of the error.

Projection (continuous, as in the paper's [22]): inside a band of width `projection_band` times the box size at
each bound, the component of the update that points outward is scaled down linearly to zero at the bound; the
update is continuous in theta_hat and in the raw update. A discrete Euler step can still overshoot by one step,
so the estimate is finally clipped to the box (never active in the tests' runs unless the step is huge).

Discrete time: explicit Euler of (27), (29) with the controller period; e, r use the measured q, qdot.

Reference and kernels: `OuterLoop.step_reference` is the law in numpy for any DOF; `OuterLoop._step_planar`
(3 DOF) and `OuterLoop._step_spatial` (6 DOF, the regressor's rotational block from
`model.dynamics.spatial_regressor_rot`) are the kernels in Python floats that the robots run;
tests/test_kernels.py ties each to the reference.
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_rt.model.dynamics import planar_regressor, spatial_regressor, spatial_regressor_rot


def projection(
    x: np.ndarray, y: np.ndarray, lo: np.ndarray, hi: np.ndarray, band: float, out: np.ndarray | None = None
) -> np.ndarray:
    """Continuous box projection of the update y at x (element-wise)."""
    if out is None:
        out = np.empty_like(y)
    width = band * (hi - lo)
    up = np.clip((x - (hi - width)) / width, 0.0, 1.0)  # 0 inside, 1 at the upper bound
    down = np.clip(((lo + width) - x) / width, 0.0, 1.0)  # 0 inside, 1 at the lower bound
    scale = np.where(y > 0, 1.0 - up, 1.0 - down)
    np.multiply(y, scale, out=out)
    return out


class OuterLoop:
    """The paper's outer loop as a small stateful class: reset(), step()."""

    def __init__(self, dof: int, gains: dict, gravity: float = 9.81):
        self.dof = dof
        self.g = float(gravity)
        self.kp = np.asarray(gains["kp"], float)
        self.kd = np.asarray(gains["kd"], float)
        self.alpha1 = float(gains["alpha1"])
        self.gamma_theta = np.asarray(gains["gamma_theta"], float)
        self.gamma_delta = float(gains["gamma_delta"])
        self.sigma1 = float(gains["sigma1"])
        self.sigma2 = float(gains["sigma2"])
        self.epsilon = float(gains["epsilon"])
        self.theta_min = np.asarray(gains["theta_min"], float)
        self.theta_max = np.asarray(gains["theta_max"], float)
        self.delta_max = float(gains["delta_max"])
        self.band = float(gains.get("projection_band", 0.05))
        self.adapt = bool(gains.get("adapt", True))  # theta_hat adaptation (27)
        self.adapt_delta = bool(gains.get("adapt_delta", True))  # delta_hat adaptation (29)
        self.theta_hat0 = np.asarray(gains["theta_hat0"], float).copy()
        self.delta_hat0 = float(gains["delta_hat0"])
        self.n_params = self.theta_hat0.size
        # work arrays
        # e, r, u and tau0 are the rows of one array: the spatial kernel writes all four in one call
        self._eru = np.zeros((4, dof))
        self.e, self.r, self.u, self.tau0 = self._eru
        self._Y = np.zeros((dof, self.n_params))
        self._kp_l = self.kp.tolist()
        self._kd_l = self.kd.tolist()
        self._gamma_l = self.gamma_theta.tolist()
        self._lo_l = self.theta_min.tolist()
        self._hi_l = self.theta_max.tolist()
        self.reset()

    def reset(self):
        self.theta_hat = self.theta_hat0.copy()
        self.delta_hat = self.delta_hat0
        self.e[:] = 0.0
        self.r[:] = 0.0

    def regressor(self, qd, qd_dot, qd_ddot) -> np.ndarray:
        if self.dof == 3:
            return planar_regressor(qd_ddot, self.g, self._Y)
        self._Y[:] = spatial_regressor(qd, qd_dot, qd_ddot, self.g)
        return self._Y

    def step(self, q, qdot, qd, qd_dot, qd_ddot, dt: float) -> np.ndarray:
        """Wrench tau0 (eq. 26) for this cycle; updates the estimates (eqs. 27, 29) by one Euler step.

        Returns an internal array, overwritten by the next call. The planar robot runs the kernel
        :meth:`_step_planar`, the spatial one :meth:`_step_spatial`, any other :meth:`step_reference`."""
        if self.dof == 3:
            return self._step_planar(q, qdot, qd, qd_dot, qd_ddot, dt)
        if self.dof == 6 and self.n_params == 4:
            return self._step_spatial(q, qdot, qd, qd_dot, qd_ddot, dt)
        return self.step_reference(q, qdot, qd, qd_dot, qd_ddot, dt)

    # -- reference: the law in numpy, any DOF ---------------------------------------------------------------
    def step_reference(self, q, qdot, qd, qd_dot, qd_ddot, dt: float) -> np.ndarray:
        """Eqs. 14, 17, 26-29 as written, in numpy, for any DOF (the spatial robot runs it)."""
        e = q - qd  # (14)
        tanh_e = np.tanh(e)
        r = qdot - qd_dot + self.alpha1 * tanh_e  # (17)
        Y = self.regressor(qd, qd_dot, qd_ddot)  # Y_d (9)
        theta = self.theta_hat
        r_norm = math.sqrt(float(r @ r))
        dh = self.delta_hat
        u = r * (-(dh * dh) / (r_norm * dh + self.epsilon))  # (28)
        tau0 = Y @ theta - self.kp * tanh_e - self.kd * np.tanh(r) + u  # (26)
        self.e[:] = e
        self.r[:] = r
        self.u[:] = u
        self.tau0[:] = tau0
        if self.adapt:  # (27)
            raw = -self.gamma_theta * (r @ Y + self.sigma1 * theta)
            theta_dot = projection(theta, raw, self.theta_min, self.theta_max, self.band)
            np.clip(theta + dt * theta_dot, self.theta_min, self.theta_max, out=self.theta_hat)
        if self.adapt_delta:  # (29)
            dd = self.gamma_delta * (r_norm - self.sigma2 * dh)
            dd = _proj1(dh, dd, 0.0, self.delta_max, self.band * self.delta_max)
            self.delta_hat = min(max(dh + dt * dd, 0.0), self.delta_max)
        return self.tau0

    # -- kernel: the planar law in Python floats (reference: step_reference) --------------------------------
    def _step_planar(self, q, qdot, qd, qd_dot, qd_ddot, dt):
        """:meth:`step_reference` for dof = 3, unrolled in Python floats with the sparse regressor of eq. 91
        (numpy's per-call cost dominates on 3-vectors). tests/test_kernels.py ties the two."""
        tanh = math.tanh
        q0, q1, q2 = q.tolist() if isinstance(q, np.ndarray) else q
        v0, v1, v2 = qdot.tolist() if isinstance(qdot, np.ndarray) else qdot
        d0, d1, d2 = qd.tolist()
        dv0, dv1, dv2 = qd_dot.tolist()
        a0, a1, a2 = qd_ddot.tolist()
        e0, e1, e2 = q0 - d0, q1 - d1, q2 - d2
        t0, t1, t2 = tanh(e0), tanh(e1), tanh(e2)
        al = self.alpha1
        r0, r1, r2 = v0 - dv0 + al * t0, v1 - dv1 + al * t1, v2 - dv2 + al * t2
        y00, y10, y21 = a0, self.g + a1, a2  # eq. 91
        m_hat, i_hat = self.theta_hat.tolist()
        rn = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        dh = self.delta_hat
        c = -(dh * dh) / (rn * dh + self.epsilon)
        u0, u1, u2 = c * r0, c * r1, c * r2
        kp0, kp1, kp2 = self._kp_l
        kd0, kd1, kd2 = self._kd_l
        w0 = y00 * m_hat - kp0 * t0 - kd0 * tanh(r0) + u0
        w1 = y10 * m_hat - kp1 * t1 - kd1 * tanh(r1) + u1
        w2 = y21 * i_hat - kp2 * t2 - kd2 * tanh(r2) + u2
        self.e[0], self.e[1], self.e[2] = e0, e1, e2
        self.r[0], self.r[1], self.r[2] = r0, r1, r2
        self.u[0], self.u[1], self.u[2] = u0, u1, u2
        tau0 = self.tau0
        tau0[0], tau0[1], tau0[2] = w0, w1, w2
        if self.adapt:
            g0, g1 = self._gamma_l
            s1 = self.sigma1
            lo0, lo1 = self._lo_l
            hi0, hi1 = self._hi_l
            up0 = -g0 * (y00 * r0 + y10 * r1 + s1 * m_hat)
            up1 = -g1 * (y21 * r2 + s1 * i_hat)
            m_new = m_hat + dt * _proj1(m_hat, up0, lo0, hi0, self.band * (hi0 - lo0))
            i_new = i_hat + dt * _proj1(i_hat, up1, lo1, hi1, self.band * (hi1 - lo1))
            th = self.theta_hat
            th[0] = min(max(m_new, lo0), hi0)
            th[1] = min(max(i_new, lo1), hi1)
        if self.adapt_delta:
            dd = self.gamma_delta * (rn - self.sigma2 * dh)
            dd = _proj1(dh, dd, 0.0, self.delta_max, self.band * self.delta_max)
            self.delta_hat = min(max(dh + dt * dd, 0.0), self.delta_max)
        return tau0

    # -- kernel: the spatial law in Python floats (reference: step_reference) -------------------------------
    def _step_spatial(self, q, qdot, qd, qd_dot, qd_ddot, dt):
        """:meth:`step_reference` for dof = 6 in Python floats, with the regressor of eq. 9 in its sparse form
        (column 0 translational, the 3 x 3 rotational block of `spatial_regressor_rot`). tests/test_kernels.py
        ties the two."""
        tanh = math.tanh
        ql = q.tolist() if isinstance(q, np.ndarray) else list(q)
        vl = qdot.tolist() if isinstance(qdot, np.ndarray) else list(qdot)
        dl, dvl, al_ = qd.tolist(), qd_dot.tolist(), qd_ddot.tolist()
        alpha = self.alpha1
        e = [a - b for a, b in zip(ql, dl)]  # (14)
        te = [tanh(x) for x in e]
        r = [v - dv + alpha * t for v, dv, t in zip(vl, dvl, te)]  # (17)
        y0, y1, y2 = al_[0], al_[1], al_[2] + self.g  # column 0 of Y_d
        y33, y34, y35, y43, y44, y45, y53, y54, y55 = spatial_regressor_rot(dl, dvl, al_)
        m_hat, i0, i1, i2 = self.theta_hat.tolist()
        r0, r1, r2, r3, r4, r5 = r
        rn = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3 + r4 * r4 + r5 * r5)
        dh = self.delta_hat
        c = -(dh * dh) / (rn * dh + self.epsilon)
        u = [c * x for x in r]  # (28)
        yt = (
            y0 * m_hat,
            y1 * m_hat,
            y2 * m_hat,
            y33 * i0 + y34 * i1 + y35 * i2,
            y43 * i0 + y44 * i1 + y45 * i2,
            y53 * i0 + y54 * i1 + y55 * i2,
        )
        w = [a - kp * t - kd * tanh(ri) + ui for a, kp, t, kd, ri, ui in zip(yt, self._kp_l, te, self._kd_l, r, u)]
        self._eru[:] = (e, r, u, w)  # w: tau0 of eq. (26)
        tau0 = self.tau0
        if self.adapt:  # (27)
            s1 = self.sigma1
            th = (m_hat, i0, i1, i2)
            ry = (
                y0 * r0 + y1 * r1 + y2 * r2,
                y33 * r3 + y43 * r4 + y53 * r5,
                y34 * r3 + y44 * r4 + y54 * r5,
                y35 * r3 + y45 * r4 + y55 * r5,
            )
            band = self.band
            new = [0.0] * 4
            for j in range(4):
                tj, lo, hi = th[j], self._lo_l[j], self._hi_l[j]
                up = -self._gamma_l[j] * (ry[j] + s1 * tj)
                v = tj + dt * _proj1(tj, up, lo, hi, band * (hi - lo))
                new[j] = lo if v < lo else (hi if v > hi else v)
            self.theta_hat[:] = new
        if self.adapt_delta:  # (29)
            dd = self.gamma_delta * (rn - self.sigma2 * dh)
            dd = _proj1(dh, dd, 0.0, self.delta_max, self.band * self.delta_max)
            self.delta_hat = min(max(dh + dt * dd, 0.0), self.delta_max)
        return tau0


def _proj1(x: float, y: float, lo: float, hi: float, width: float) -> float:
    """Scalar form of `projection`."""
    if y > 0:
        return y * (1.0 - min(max((x - (hi - width)) / width, 0.0), 1.0))
    return y * (1.0 - min(max(((lo + width) - x) / width, 0.0), 1.0))
