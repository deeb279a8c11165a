"""Inner (tension) loops through the actuator-gearbox model of eq. 13:

    r_p tau = tau_m - tau_g(omega),     tau_g(omega) = F_dg omega + F_sg tanh(k omega)          (13)

with omega the pulley shaft speed (positive winding in, omega = -ldot / r_p) and tau_m the torque at the pulley
shaft (after the gearbox).

RISE (eqs. 60-63 and 81). With e_tau = tau - tau_d:

    chi(t) = (ks+1) e_tau(t) - (ks+1) e_tau(0) + int_0^t [(ks+1) alpha2 e_tau + kr sgn(e_tau)] dt       (63)
    tau_m  = r_p tau_d + tau_g_hat(omega) - int_0^t chi dt                                              (81)

Eq. 81 is the time integral of the dynamic-extension law (62) and needs no derivative of the measured tension.
The extracted text of (63) reads "2kr" in front of sgn(.), while the closed-loop error dynamics (65) carry kr;
we use kr, which is what (65), Lemma 1 and condition (69) are stated for.

Discrete time (period T): the integrals are accumulated with the rectangle rule in the order
  nu += T ((ks+1) alpha2 e + kr sgn e);  chi = (ks+1)(e - e0) + nu;  X += T chi;  tau_m = r_p tau_d + tau_g_hat - X.
With the static actuator of eq. 13 the loop from X to e_tau is e_tau = (tau_g_hat - tau_g - X) / r_p, so the
discrete loop gain is T (ks+1) / r_p (0.15 for Table 1 at 1 kHz), well inside the stability limit 2.

PID baseline: tau_m = r_p tau_d + tau_g_hat(omega) - r_p (Kp e + Ki int e + Kd de/dt), the derivative of the
measured tension taken through a first-order filter at d_filter_hz and the integral clamped to +-i_limit (N s).
Tuning method (docs/reproduction.md): the plant from the correction (in newtons of tension) to e_tau is a unit
static gain with one sample of delay (the torque computed at t_k acts until t_k+1). The discrete loop
e_{k+1} = (1 - Kp_eq) e_k with integral gain g = Ki T is deadbeat at g = 1 and has a closed-loop time constant
about T / g; the default PID (Kp = 0.2, Ki = 150 /s, Kd = 0) is the lambda-tuning for a 5 ms closed-loop time
constant with a 20 % proportional share, a conventional choice that keeps > 60 degrees of phase margin with the
one-sample delay and that does not amplify load-cell noise the way a large Kp does.
"""

from __future__ import annotations

import math

import numpy as np


def gearbox_friction(omega, viscous, coulomb, k: float = 10.0, out=None):
    """tau_g(omega) = viscous omega + coulomb tanh(k omega), element-wise (N m at the pulley)."""
    if out is None:
        return viscous * omega + coulomb * np.tanh(k * omega)
    np.multiply(omega, k, out=out)
    np.tanh(out, out=out)
    out *= coulomb
    out += viscous * omega
    return out


class RiseInnerLoop:
    def __init__(
        self,
        n: int,
        pulley_radius: float,
        ks: float,
        kr: float,
        alpha2: float,
        comp_viscous,
        comp_coulomb,
        friction_tanh: float = 10.0,
    ):
        self.n = n
        self.rp = float(pulley_radius)
        self.ks1 = float(ks) + 1.0
        self.kr = float(kr)
        self.alpha2 = float(alpha2)
        self.cv = np.broadcast_to(np.asarray(comp_viscous, float), (n,)).copy()
        self.cc = np.broadcast_to(np.asarray(comp_coulomb, float), (n,)).copy()
        self.k = float(friction_tanh)
        self.tau_m = np.zeros(n)
        self.e = np.zeros(n)
        self.chi = np.zeros(n)
        self._tg = np.zeros(n)
        self._sg = np.zeros(n)
        self.limit = math.inf  # |tau_m| clamp (the drive limit), set by the controller
        self.n_saturated = 0
        self._cv_l = self.cv.tolist()
        self._cc_l = self.cc.tolist()
        self._out_l = [0.0] * n
        self.reset()

    def reset(self):
        self.nu = np.zeros(self.n)
        self.X = np.zeros(self.n)
        self.e0 = None
        self._nu_l = [0.0] * self.n
        self._X_l = [0.0] * self.n
        self._e0_l = None

    def step(self, tau_meas, tau_d, omega, dt: float) -> np.ndarray:
        """One period of eq. 81. Scalar loop for small n (numpy call overhead dominates 4-vectors);
        `step_reference` is the vectorised form; tests/test_kernels.py ties the two."""
        if self.n > 8:
            return self.step_reference(tau_meas, tau_d, omega, dt)
        tm = tau_meas.tolist() if isinstance(tau_meas, np.ndarray) else list(tau_meas)
        td = tau_d.tolist() if isinstance(tau_d, np.ndarray) else list(tau_d)
        om = omega.tolist() if isinstance(omega, np.ndarray) else list(omega)
        if self._e0_l is None:
            self._e0_l = [a - b for a, b in zip(tm, td)]
            self.e0 = np.array(self._e0_l)
        ks1, kr, rp, k = self.ks1, self.kr, self.rp, self.k
        ks1a2 = ks1 * self.alpha2  # (ks1 * a2) * e, the same product as the reference's
        nu, X, e0 = self._nu_l, self._X_l, self._e0_l
        out = self._out_l
        tanh = math.tanh
        lim = self.limit
        sat = 0
        i = 0
        for tmi, tdi, w, cvi, cci, e0i in zip(tm, td, om, self._cv_l, self._cc_l, e0):
            e = tmi - tdi
            sg = 1.0 if e > 0 else (-1.0 if e < 0 else 0.0)
            nui = nu[i] + dt * (ks1a2 * e + kr * sg)
            nu[i] = nui
            Xi = X[i] + dt * (ks1 * (e - e0i) + nui)
            X[i] = Xi
            v = rp * tdi + cvi * w + cci * tanh(k * w) - Xi
            if v > lim:
                v, sat = lim, sat + 1
            elif v < -lim:
                v, sat = -lim, sat + 1
            out[i] = v
            i += 1
        self.n_saturated = sat
        self.tau_m[:] = out
        return self.tau_m

    def step_reference(self, tau_meas, tau_d, omega, dt: float) -> np.ndarray:
        e = self.e
        np.subtract(tau_meas, tau_d, out=e)
        if self.e0 is None:
            self.e0 = e.copy()
        np.sign(e, out=self._sg)
        self._sg *= self.kr
        self._sg += (self.ks1 * self.alpha2) * e
        self._sg *= dt
        self.nu += self._sg
        chi = self.chi
        np.subtract(e, self.e0, out=chi)
        chi *= self.ks1
        chi += self.nu
        self.X += dt * chi
        gearbox_friction(omega, self.cv, self.cc, self.k, out=self._tg)
        out = self.tau_m
        np.multiply(tau_d, self.rp, out=out)
        out += self._tg
        out -= self.X
        return self._clamp(out)

    def _clamp(self, out):
        lim = self.limit
        self.n_saturated = int(np.count_nonzero(np.abs(out) > lim))
        if self.n_saturated:
            np.clip(out, -lim, lim, out=out)
        return out


class PidInnerLoop:
    def __init__(
        self,
        n: int,
        pulley_radius: float,
        kp: float,
        ki: float,
        kd: float,
        d_filter_hz: float,
        i_limit: float,
        comp_viscous,
        comp_coulomb,
        friction_tanh: float = 10.0,
    ):
        self.n = n
        self.rp = float(pulley_radius)
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.wf = 2.0 * np.pi * float(d_filter_hz)
        self.i_limit = float(i_limit)
        self.cv = np.broadcast_to(np.asarray(comp_viscous, float), (n,)).copy()
        self.cc = np.broadcast_to(np.asarray(comp_coulomb, float), (n,)).copy()
        self.k = float(friction_tanh)
        self.tau_m = np.zeros(n)
        self.e = np.zeros(n)
        self._tg = np.zeros(n)
        self.limit = math.inf
        self.n_saturated = 0
        self.reset()

    def reset(self):
        self.i = np.zeros(self.n)
        self.d = np.zeros(self.n)
        self.e_prev = None

    def step(self, tau_meas, tau_d, omega, dt: float) -> np.ndarray:
        e = self.e
        np.subtract(tau_meas, tau_d, out=e)
        self.i += dt * e
        np.clip(self.i, -self.i_limit, self.i_limit, out=self.i)
        if self.kd > 0:
            if self.e_prev is None:
                self.e_prev = e.copy()
            a = self.wf * dt / (1.0 + self.wf * dt)
            self.d += a * ((e - self.e_prev) / dt - self.d)
            self.e_prev[:] = e
        gearbox_friction(omega, self.cv, self.cc, self.k, out=self._tg)
        out = self.tau_m
        np.multiply(tau_d, self.rp, out=out)
        out += self._tg
        out -= self.rp * (self.kp * e + self.ki * self.i + self.kd * self.d)
        return RiseInnerLoop._clamp(self, out)


def make_inner_loop(rig) -> RiseInnerLoop | PidInnerLoop:
    a, c = rig.actuator, rig.control
    if c["inner"] == "rise":
        r = c["rise"]
        return RiseInnerLoop(
            rig.n,
            a["pulley_radius"],
            r["ks"],
            r["kr"],
            r["alpha2"],
            a["comp_viscous"],
            a["comp_coulomb"],
            a["friction_tanh"],
        )
    p = c["pid"]
    return PidInnerLoop(
        rig.n,
        a["pulley_radius"],
        p["kp"],
        p["ki"],
        p["kd"],
        p["d_filter_hz"],
        p["i_limit"],
        a["comp_viscous"],
        a["comp_coulomb"],
        a["friction_tanh"],
    )
