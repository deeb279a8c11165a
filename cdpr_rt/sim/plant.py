"""The simulated robot: rigid-body dynamics (eq. 5 / 88-90) with the disturbance of Section 4, driven through
the actuator-gearbox model of eq. 13, integrated with a fixed-step RK4 finer than the controller period while
the motor torque is held (zero-order hold).

The plant keeps its own true parameters (rig [plant] table): mass and inertia, gearbox friction, and optional
cable-anchor errors, so the controller's nominal model differs from it where the config says so.

Cables cannot push: a cable whose eq.-13 tension would be negative goes slack (tension 0) and is counted.

:class:`Plant` is the reference; :class:`PlanarStepper` is its fast kernel for planar rigs (same equations in
scalar floats), and :func:`locked_tension` the tension law of a cable whose winch a holding brake has locked.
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
        self.body = RigidBody(
            rig.dof, p["mass"], p["inertia"], rig.body.gravity, rig.body.viscous.copy(), rig.body.coulomb.copy()
        )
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


def rest_shift(lk, t: float) -> tuple[float, float]:
    """(rest-length shift, its rate) of a locked cable at time t: the pulley, paying out at ``v0`` when its brake
    engaged at ``t0``, decelerates linearly to standstill over the brake's rise time."""
    v0, t0, rise = lk[4], lk[5], lk[6]
    if v0 == 0.0:
        return 0.0, 0.0
    s = t - t0
    if s <= 0.0:
        return 0.0, v0
    if s >= rise:
        return 0.5 * v0 * rise, 0.0
    return v0 * (s - 0.5 * s * s / rise), v0 * (1.0 - s / rise)


def locked_tension(lk, ln: float, ldot: float, t: float) -> float:
    """Tension of a braked cable (may be negative: slack, clamped by the caller) of length ln, payout speed
    ldot, at time t. ``lk`` describes the lock: (k, c, l_rest0, hold, v0, t0, rise) = stiffness (N/m), damping
    (N s/m), rest length at locking (m), holding tension (N), payout speed at locking (m/s), locking time (s),
    the brake's rise time (s) (sim_bus.sim_robot.brakes.BrakedPlant.lock builds it)."""
    sh, rate = rest_shift(lk, t)
    tau = lk[0] * (ln - lk[2] - sh) + lk[1] * (ldot - rate)
    return lk[3] if tau > lk[3] else tau


class PlanarStepper:
    """The fast kernel of :meth:`Plant.advance` and :meth:`Plant.measure` for a planar plant (dof 3): the same
    equations and RK4 in plain floats, the stages unrolled into scalars (numpy's per-call overhead dominates on
    3 x 4 arrays; ``python bench/standins.py`` prints both). It reads and writes the plant's state (q, qd, t,
    tau_m, tau, omega, slack_events), so the two can be swapped between steps; tests/test_sim_robot.py checks it
    against Plant. Cables locked by a brake (``plant.locks``, see :func:`locked_tension`) are integrated as the
    braked plant of sim_bus does, calling ``plant.slip`` after each RK4 step."""

    def __init__(self, plant):
        g = plant.geometry
        self.n = len(g.A)
        self.locks = self._no_locks = [None] * self.n
        fv = [float(v) for v in np.broadcast_to(plant.fv, (self.n,))]
        fc = [float(v) for v in np.broadcast_to(plant.fc, (self.n,))]
        self.pts = [
            (float(a[0]), float(a[1]), float(b[0]), float(b[1]), fv[i], fc[i]) for i, (a, b) in enumerate(zip(g.A, g.B))
        ]
        self.rp = float(plant.rp)
        self.fk = float(plant.fk)
        b = plant.body
        self.inv_m = (1.0 / b.mass, 1.0 / b.mass, 1.0 / float(b.inertia[0]))
        self.G = (0.0, b.mass * b.gravity, 0.0)
        self.bv = tuple(float(v) for v in b.viscous)
        self.bc = tuple(float(v) for v in b.coulomb)
        self.beps = float(b.coulomb_eps)
        self.dist = tuple(float(v) for v in np.broadcast_to(plant.dist_amp, (3,)))
        self.dist_w = float(plant.dist_w)

    def deriv(self, t, x, y, phi, vx, vy, vphi, tau_m):
        """(ax, ay, aphi) at the state; tau_m a list of pulley torques."""
        c, s_ = math.cos(phi), math.sin(phi)
        fx = fy = mz = 0.0
        rp, fk = self.rp, self.fk
        tanh, sqrt = math.tanh, math.sqrt
        locks = self.locks
        i = 0
        for ax, ay, bx0, by0, fv, fc in self.pts:
            bx = bx0 * c - by0 * s_
            by = bx0 * s_ + by0 * c
            sx = bx + x - ax
            sy = by + y - ay
            ln = sqrt(sx * sx + sy * sy)
            inv = 1.0 / ln
            ux, uy = sx * inv, sy * inv
            j2 = by * ux - bx * uy
            omega = (-ux * vx - uy * vy + j2 * vphi) / rp  # -ldot / rp, ldot = -J^T qd
            lk = locks[i]
            if lk is None:
                tau = (tau_m[i] - (fv * omega + fc * tanh(fk * omega))) / rp
            else:  # braked winch: the cable's own stretch
                tau = locked_tension(lk, ln, -rp * omega, t)
            i += 1
            if tau > 0.0:
                fx -= ux * tau
                fy -= uy * tau
                mz += j2 * tau
        sd = math.sin(self.dist_w * t)
        d, G, bv, bc, eps, im = self.dist, self.G, self.bv, self.bc, self.beps, self.inv_m
        return (
            (fx - sd * d[0] - G[0] - bv[0] * vx - bc[0] * tanh(vx / eps)) * im[0],
            (fy - sd * d[1] - G[1] - bv[1] * vy - bc[1] * tanh(vy / eps)) * im[1],
            (mz - sd * d[2] - G[2] - bv[2] * vphi - bc[2] * tanh(vphi / eps)) * im[2],
        )

    def advance(self, plant, tau_m, duration: float) -> None:
        locks = self.locks = getattr(plant, "locks", self._no_locks)
        braked = any(lk is not None for lk in locks)
        tm = [float(v) for v in tau_m]
        plant.tau_m = np.array(tm)
        steps = max(1, int(round(duration / plant.dt)))
        h = duration / steps
        h2, h6 = h / 2, h / 6
        x, y, p = (float(v) for v in plant.q)
        vx, vy, vp = (float(v) for v in plant.qd)
        t = plant.t
        f = self.deriv
        for _ in range(steps):
            a1x, a1y, a1p = f(t, x, y, p, vx, vy, vp, tm)
            v2x, v2y, v2p = vx + h2 * a1x, vy + h2 * a1y, vp + h2 * a1p
            a2x, a2y, a2p = f(t + h2, x + h2 * vx, y + h2 * vy, p + h2 * vp, v2x, v2y, v2p, tm)
            v3x, v3y, v3p = vx + h2 * a2x, vy + h2 * a2y, vp + h2 * a2p
            a3x, a3y, a3p = f(t + h2, x + h2 * v2x, y + h2 * v2y, p + h2 * v2p, v3x, v3y, v3p, tm)
            v4x, v4y, v4p = vx + h * a3x, vy + h * a3y, vp + h * a3p
            a4x, a4y, a4p = f(t + h, x + h * v3x, y + h * v3y, p + h * v3p, v4x, v4y, v4p, tm)
            x += h6 * (vx + 2 * v2x + 2 * v3x + v4x)
            y += h6 * (vy + 2 * v2y + 2 * v3y + v4y)
            p += h6 * (vp + 2 * v2p + 2 * v3p + v4p)
            vx += h6 * (a1x + 2 * a2x + 2 * a3x + a4x)
            vy += h6 * (a1y + 2 * a2y + 2 * a3y + a4y)
            vp += h6 * (a1p + 2 * a2p + 2 * a3p + a4p)
            t += h
            if braked:
                plant.slip((x, y, p), t)
        plant.q, plant.qd, plant.t = np.array((x, y, p)), np.array((vx, vy, vp)), t
        self.measure(plant, tm)

    def measure(self, plant, tm) -> None:
        """Plant.measure (tension and shaft speed at the present state) in floats."""
        x, y, p = plant.q.tolist()
        vx, vy, vp = plant.qd.tolist()
        c, s_ = math.cos(p), math.sin(p)
        rp, fk = self.rp, self.fk
        locks = getattr(plant, "locks", self._no_locks)
        tau_out, om_out, lengths = [], [], []
        slack = 0
        for i, (ax, ay, bx0, by0, fv, fc) in enumerate(self.pts):
            bx = bx0 * c - by0 * s_
            by = bx0 * s_ + by0 * c
            sx = bx + x - ax
            sy = by + y - ay
            ln = math.sqrt(sx * sx + sy * sy)
            lengths.append(ln)
            inv = 1.0 / ln
            ux, uy = sx * inv, sy * inv
            omega = (-ux * vx - uy * vy + (by * ux - bx * uy) * vp) / rp
            lk = locks[i]
            if lk is None:
                tau = (tm[i] - (fv * omega + fc * math.tanh(fk * omega))) / rp
            else:
                tau = locked_tension(lk, ln, -rp * omega, plant.t)
            if tau < 0.0:
                slack += 1
                tau = 0.0
            tau_out.append(tau)
            om_out.append(omega)
        plant.slack_events += slack
        plant.tau = np.array(tau_out)
        plant.omega = np.array(om_out)
        self.lengths = lengths  # cable lengths at plant.q (the drives' position feedback)
        self.lengths_q = (x, y, p)

    def wrench_error(self, plant, tm) -> float:
        """||J tau - G|| at rest (qd = 0) on the fixture with pulley torques tm (SimRobot.wrench_error); J from
        the plant's own geometry (Geometry.structure_matrix, its scalar planar path)."""
        j0, j1, j2 = plant.geometry.structure_matrix(plant.q).tolist()
        rp = self.rp
        fx = fy = mz = 0.0
        for i, t in enumerate(tm):
            tau = t / rp  # omega = 0: no gearbox friction
            if tau > 0.0:
                fx += j0[i] * tau
                fy += j1[i] * tau
                mz += j2[i] * tau
        G = self.G
        return math.sqrt((fx - G[0]) ** 2 + (fy - G[1]) ** 2 + (mz - G[2]) ** 2)
