"""The winches' holding brakes: their options from the rig file and the plant whose winches they lock."""

from __future__ import annotations

import math

import numpy as np

from cdpr_rt.config import Section
from cdpr_rt.sim.plant import Plant, locked_tension, rest_shift


def brake_options(rig) -> dict:
    """The winches' holding brakes: ``[actuator] brake`` (bool), ``brake_delay`` (s, engage delay),
    ``brake_torque`` (N m at the pulley shaft, the holding torque), ``brake_hold`` (the drive keeps its last torque
    until its brake has engaged), each overridden by the same key in ``[plant]``
    (the simulated robot's truth); ``[plant] cable_ea`` (N, the cable's axial stiffness E*A) and
    ``cable_damping_ratio`` give the locked cable's spring-damper."""
    act = Section(rig.raw.get("actuator", {}) or {}, "actuator", rig.source)
    pl = Section(rig.raw.get("plant", {}) or {}, "plant", rig.source)
    enabled = act.boolean("brake", False)
    delay = act.number("brake_delay", 0.02, min=0.0, max=1.0)
    torque = act.number("brake_torque", 2.0 * float(rig.actuator["max_torque"]), positive=True)
    return {
        "enabled": pl.boolean("brake", enabled),
        "delay": pl.number("brake_delay", delay, min=0.0, max=1.0),
        "torque": pl.number("brake_torque", torque, positive=True),
        "cable_ea": pl.number("cable_ea", 2.0e5, positive=True),
        "damping_ratio": pl.number("cable_damping_ratio", 0.1, min=0.0, max=2.0),
        "hold": pl.boolean("brake_hold", act.boolean("brake_hold", True)),
        "rise": pl.number("brake_rise", act.number("brake_rise", 0.02, min=0.0, max=1.0), min=0.0, max=1.0),
    }


class BrakedPlant(Plant):
    """:class:`~cdpr_rt.sim.plant.Plant` whose winches can be locked by their holding brakes.

    A free winch follows eq. 13 (tension from the motor torque through the gearbox). A locked one does not turn:
    the cable from its pulley to the end-effector is then an elastic member of rest length ``l_r``, tension
    ``k (l - l_r) + c ldot`` (``k = EA / l`` at locking, ``c = 2 zeta sqrt(k m / n)``), zero when slack and at most
    the holding tension ``brake_torque / r_p``: beyond it the brake slips and the cable pays out (``l_r`` follows,
    :meth:`slip`, once per integration step). Locking keeps the tension continuous: ``l_r = l - tau / k`` with
    ``tau`` the tension at that instant (the cable's elastic stretch is there already).

    Why a spring-damper and not a hard constraint: it handles any mix of locked and driven cables with the same
    RK4, and its modes stay far inside RK4's stability region at the plant's steps: the stiffest translation
    mode is about sqrt(2 k / m) (two cables per direction of the square frame), 224 rad/s with EA = 2e5 N, l ~ 0.8
    m, m = 8 kg, i.e. omega h = 0.22 at the real-time 1 ms step and 0.06 at lockstep's 0.25 ms (RK4 is stable
    to |lambda h| ~ 2.8 on the imaginary axis, accurate to a few 1e-4 per period at 0.22); the damping adds
    2 zeta omega ~ 45 /s. The sag it gives under the robot's weight is m g / (2 k) ~ 0.2 mm."""

    def __init__(self, rig, brakes: dict | None = None, **kw):
        super().__init__(rig, **kw)
        self.brakes = brakes or brake_options(rig)
        self.hold_tension = float(self.brakes["torque"]) / float(self.rp)
        self.locks: list = [None] * self.n  # per cable None or (k, c, l_rest0, hold, v0, t0, rise)
        self.any_locked = False
        self._t_eval = 0.0  # the time cable_state is evaluated at (RK4 stage, measure)

    def lock(self, i: int) -> None:
        """Engage winch i's brake at the present state: from now on the pulley decelerates from its present
        payout speed to standstill over ``brake_rise`` (the brake's torque rising, the pulley slipping meanwhile),
        then holds."""
        ln = float(self.geometry.lengths(self.q)[i])
        k = float(self.brakes["cable_ea"]) / ln
        c = 2.0 * float(self.brakes["damping_ratio"]) * math.sqrt(k * self.body.mass / self.n)
        tau = min(max(float(self.tau[i]), 0.0), self.hold_tension)
        v0 = -float(self.rp) * float(self.omega[i])  # payout speed, ldot = -r_p omega
        rise = float(self.brakes["rise"])
        self.locks[i] = (k, c, ln - tau / k, self.hold_tension, v0 if rise > 0 else 0.0, float(self.t), rise)
        self.any_locked = True

    def unlock(self, i: int) -> None:
        self.locks[i] = None
        self.any_locked = any(lk is not None for lk in self.locks)

    def slip(self, q=None, t=None) -> None:
        """A brake loaded beyond its holding torque slips: the rest length follows so that the spring's tension
        is the holding tension."""
        lengths = self.geometry.lengths(np.asarray(self.q if q is None else q, float))
        t = self.t if t is None else t
        for i, lk in enumerate(self.locks):
            if lk is not None:
                k, th = lk[0], lk[3]
                sh = rest_shift(lk, t)[0]
                if k * (lengths[i] - lk[2] - sh) > th:
                    self.locks[i] = (k, lk[1], float(lengths[i]) - th / k - sh, th, lk[4], lk[5], lk[6])

    def cable_state(self, q, qd, tau_m):
        J, tau, omega, raw = super().cable_state(q, qd, tau_m)
        if not self.any_locked:
            return J, tau, omega, raw
        lengths = self.geometry.lengths(q)
        raw = raw.copy()
        t = self._t_eval
        for i, lk in enumerate(self.locks):
            if lk is not None:
                raw[i] = locked_tension(lk, float(lengths[i]), -float(self.rp) * float(omega[i]), t)
        return J, np.maximum(raw, 0.0), omega, raw

    def _deriv(self, t, q, qd, tau_m):
        self._t_eval = t
        return super()._deriv(t, q, qd, tau_m)

    def measure(self):
        self._t_eval = self.t
        return super().measure()

    def advance(self, tau_m, duration: float):
        if not self.any_locked:
            return super().advance(tau_m, duration)
        steps = max(1, int(round(duration / self.dt)))
        for _ in range(steps):
            super().advance(tau_m, duration / steps)
            self.slip()
