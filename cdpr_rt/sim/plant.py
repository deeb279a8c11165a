"""The simulated robot: rigid-body dynamics (eq. 5 / 88-90) with the disturbance of Section 4, driven through
the actuator-gearbox model of eq. 13, integrated with a fixed-step RK4 finer than the controller period while
the motor torque is held (zero-order hold).

The plant keeps its own true parameters (rig [plant] table): mass and inertia, gearbox friction, and optional
cable-anchor errors, so the controller's nominal model differs from it where the config says so.

Cables cannot push: a cable whose eq.-13 tension would be negative goes slack (tension 0) and is counted.
"""
from __future__ import annotations

import math

import numpy as np

from cdpr_rt.control.inner import gearbox_friction
from cdpr_rt.model.dynamics import RigidBody, forward_dynamics
from cdpr_rt.model.kinematics import Geometry


class Plant:
    def __init__(self, rig, *, q0=None, plant_dt: float | None = None):
        p = rig.plant
        self.rig = rig
        self.dof, self.n = rig.dof, rig.n
        self.body = RigidBody(rig.dof, p["mass"], p["inertia"], rig.body.gravity,
                              rig.body.viscous.copy(), rig.body.coulomb.copy())
        A = rig.geometry.A.copy()
        if p["anchor_error"] > 0:
            rng = np.random.default_rng(p["seed"])
            A += rng.uniform(-p["anchor_error"], p["anchor_error"], size=A.shape)
        self.geometry = Geometry(A, rig.geometry.B.copy())
        self.rp = rig.actuator["pulley_radius"]
        self.fv = p["friction_viscous"]
        self.fc = p["friction_coulomb"]
        self.fk = rig.actuator["friction_tanh"]
        sim = rig.simulation
        self.dist_amp = sim["disturbance"]
        self.dist_w = sim["disturbance_freq"]
        self.dt = float(plant_dt or sim["plant_dt"])
        self.t = 0.0
        self.q = np.array(rig.trajectory["q0"] if q0 is None else q0, float)
        self.qd = np.zeros(self.dof)
        self.tau_m = np.zeros(self.n)
        self.slack_events = 0
        self.tau = np.zeros(self.n)
        self.omega = np.zeros(self.n)

    def disturbance(self, t: float) -> np.ndarray:
        return math.sin(self.dist_w * t) * self.dist_amp

    def cable_state(self, q, qd, tau_m):
        """(tension, shaft speed omega) from eq. 13 at state (q, qd) and pulley torque tau_m."""
        J = self.geometry.structure_matrix(q)
        ldot = -(J.T @ qd)
        omega = -ldot / self.rp
        tau = (tau_m - gearbox_friction(omega, self.fv, self.fc, self.fk)) / self.rp
        return J, np.maximum(tau, 0.0), omega, tau

    def _deriv(self, t, q, qd, tau_m):
        J, tau, _, _ = self.cable_state(q, qd, tau_m)
        qdd = forward_dynamics(self.body, q, qd, J @ tau - self.disturbance(t))
        return qd, qdd

    def advance(self, tau_m, duration: float):
        """Integrate for `duration` seconds with tau_m held."""
        self.tau_m = np.asarray(tau_m, float).copy()
        steps = max(1, int(round(duration / self.dt)))
        h = duration / steps
        q, qd, t = self.q, self.qd, self.t
        for _ in range(steps):
            k1q, k1v = self._deriv(t, q, qd, self.tau_m)
            k2q, k2v = self._deriv(t + h / 2, q + h / 2 * k1q, qd + h / 2 * k1v, self.tau_m)
            k3q, k3v = self._deriv(t + h / 2, q + h / 2 * k2q, qd + h / 2 * k2v, self.tau_m)
            k4q, k4v = self._deriv(t + h, q + h * k3q, qd + h * k3v, self.tau_m)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            t += h
        self.q, self.qd, self.t = q, qd, t
        self.measure()

    def measure(self):
        """Update the sensor-facing quantities (tension, shaft speed) at the current state."""
        _, tau, omega, raw = self.cable_state(self.q, self.qd, self.tau_m)
        self.slack_events += int(np.count_nonzero(raw < 0))
        self.tau = tau
        self.omega = omega
        return tau, omega
