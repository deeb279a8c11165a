"""The simulated robot: rigid-body dynamics (eq. 5 / 88-90) with the disturbance of Section 4, driven through
the actuator-gearbox model of eq. 13, integrated with a fixed-step RK4 finer than the controller period while
the motor torque is held (zero-order hold).

The plant keeps its own true parameters (rig [plant] table): mass and inertia, gearbox friction, and optional
cable-anchor errors, so the controller's nominal model differs from it where the config says so.

Cables cannot push: a cable whose eq.-13 tension would be negative goes slack (tension 0) and is counted.

:class:`Plant` is the reference; :class:`PlanarStepper` and :class:`SpatialStepper` are its fast kernels for planar
and spatial rigs (same equations in scalar floats), and :func:`locked_tension` the tension law of a cable whose
winch a holding brake has locked.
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


class SpatialStepper:
    """The fast kernel of :meth:`Plant.advance` and :meth:`Plant.measure` for a spatial plant (dof 6): the same
    equations (eq. 13 through the gearbox, eq. 5 solved as :func:`cdpr_rt.model.dynamics.spatial_forward_dynamics`
    does, in angular-velocity coordinates) and the same RK4, in plain floats: the rotation, the Euler-rate matrix
    E and its inverse in closed form, each cable's u and b x u as scalars, the inertia solve through the body
    frame (I_A = R diag(I) R^T). It reads and writes the plant's state (q, qd, t, tau_m, tau, omega, slack_events)
    as :class:`PlanarStepper` does, so the two plants can be swapped between steps; tests/test_plant_kernels.py
    checks it against Plant. Cables locked by a brake (``plant.locks``, :func:`locked_tension`) are integrated as
    the braked plant of sim_bus does, calling ``plant.slip`` after each RK4 step."""

    def __init__(self, plant):
        g = plant.geometry
        if g.planar:
            raise ValueError("SpatialStepper needs a spatial plant (dof 6); PlanarStepper is the planar one")
        self.n = len(g.A)
        self.locks = self._no_locks = [None] * self.n
        fv = [float(v) for v in np.broadcast_to(plant.fv, (self.n,))]
        fc = [float(v) for v in np.broadcast_to(plant.fc, (self.n,))]
        self.pts = [
            (float(a[0]), float(a[1]), float(a[2]), float(b[0]), float(b[1]), float(b[2]), fv[i], fc[i])
            for i, (a, b) in enumerate(zip(g.A, g.B))
        ]
        self.rp = float(plant.rp)
        self.fk = float(plant.fk)
        b = plant.body
        self.inv_m = 1.0 / float(b.mass)
        self.gravity = float(b.gravity)
        self.inertia = tuple(float(v) for v in b.inertia)
        self.inv_i = tuple(1.0 / v for v in self.inertia)
        self.G = (0.0, 0.0, float(b.mass) * float(b.gravity), 0.0, 0.0, 0.0)
        self.bv = tuple(float(v) for v in b.viscous)
        self.bc = tuple(float(v) for v in b.coulomb)
        self.beps = float(b.coulomb_eps)
        self.dist = tuple(float(v) for v in np.broadcast_to(plant.dist_amp, (6,)))
        self.dist_w = float(plant.dist_w)
        self.lengths = None
        self.lengths_q = None

    def deriv(self, t, s, tau_m):
        """qdd (6 floats) at the state ``s`` = (x, y, z, phi, theta, psi, and their rates); tau_m a list of
        pulley torques."""
        x, y, z, ph, th, ps, vx, vy, vz, vph, vth, vps = s
        cos, sin = math.cos, math.sin
        cf, sf, ct, st, cp, sp = cos(ph), sin(ph), cos(th), sin(th), cos(ps), sin(ps)
        # R = Rz(psi) Ry(theta) Rx(phi) (eq. 1), E: omega (base frame) = E eta_dot
        r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
        r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
        r20, r21, r22 = -st, ct * sf, ct * cf
        w0 = cp * ct * vph - sp * vth
        w1 = sp * ct * vph + cp * vth
        w2 = vps - st * vph
        rp, fk = self.rp, self.fk
        tanh, sqrt = math.tanh, math.sqrt
        locks = self.locks
        fx = fy = fz = mx = my = mz = 0.0
        i = 0
        for ax, ay, az, bx0, by0, bz0, fv, fc in self.pts:
            bx = r00 * bx0 + r01 * by0 + r02 * bz0
            by = r10 * bx0 + r11 * by0 + r12 * bz0
            bz = r20 * bx0 + r21 * by0 + r22 * bz0
            sx, sy, sz = bx + x - ax, by + y - ay, bz + z - az
            ln = sqrt(sx * sx + sy * sy + sz * sz)
            inv = 1.0 / ln
            ux, uy, uz = sx * inv, sy * inv, sz * inv
            m0 = by * uz - bz * uy
            m1 = bz * ux - bx * uz
            m2 = bx * uy - by * ux
            ldot = ux * vx + uy * vy + uz * vz + m0 * w0 + m1 * w1 + m2 * w2  # -J^T qd
            lk = locks[i]
            if lk is None:
                omega = -ldot / rp
                tau = (tau_m[i] - (fv * omega + fc * tanh(fk * omega))) / rp
            else:  # braked winch: the cable's own stretch
                tau = locked_tension(lk, ln, ldot, t)
            i += 1
            if tau > 0.0:  # J tau = -[u; E^T (b x u)] tau
                fx -= ux * tau
                fy -= uy * tau
                fz -= uz * tau
                mx -= m0 * tau
                my -= m1 * tau
                mz -= m2 * tau
        sd = sin(self.dist_w * t)
        d, bv, bc, eps = self.dist, self.bv, self.bc, self.beps
        # the generalized wrench less J tau: disturbance and the robot's own friction (eq. 5)
        g0 = -sd * d[0] - bv[0] * vx - bc[0] * tanh(vx / eps)
        g1 = -sd * d[1] - bv[1] * vy - bc[1] * tanh(vy / eps)
        g2 = -sd * d[2] - bv[2] * vz - bc[2] * tanh(vz / eps)
        g3 = -sd * d[3] - bv[3] * vph - bc[3] * tanh(vph / eps)
        g4 = -sd * d[4] - bv[4] * vth - bc[4] * tanh(vth / eps)
        g5 = -sd * d[5] - bv[5] * vps - bc[5] * tanh(vps / eps)
        # the moment in the base frame: E^T moment = E^T (cable moment) + (g3, g4, g5)
        a = (g3 + st * g5) / ct
        mx += cp * a - sp * g4
        my += sp * a + cp * g4
        mz += g5
        # I_A w and I_A^-1 through the body frame
        i0, i1, i2 = self.inertia
        wb0 = r00 * w0 + r10 * w1 + r20 * w2
        wb1 = r01 * w0 + r11 * w1 + r21 * w2
        wb2 = r02 * w0 + r12 * w1 + r22 * w2
        h0, h1, h2 = i0 * wb0, i1 * wb1, i2 * wb2
        iw0 = r00 * h0 + r01 * h1 + r02 * h2
        iw1 = r10 * h0 + r11 * h1 + r12 * h2
        iw2 = r20 * h0 + r21 * h1 + r22 * h2
        c0 = mx - (w1 * iw2 - w2 * iw1)
        c1 = my - (w2 * iw0 - w0 * iw2)
        c2 = mz - (w0 * iw1 - w1 * iw0)
        j0, j1, j2 = self.inv_i
        cb0 = (r00 * c0 + r10 * c1 + r20 * c2) * j0
        cb1 = (r01 * c0 + r11 * c1 + r21 * c2) * j1
        cb2 = (r02 * c0 + r12 * c1 + r22 * c2) * j2
        al0 = r00 * cb0 + r01 * cb1 + r02 * cb2
        al1 = r10 * cb0 + r11 * cb1 + r12 * cb2
        al2 = r20 * cb0 + r21 * cb1 + r22 * cb2
        # eta_dd = E^-1 (alpha - Edot eta_dot)
        y0 = al0 - ((-sp * ct * vps - cp * st * vth) * vph - cp * vps * vth)
        y1 = al1 - ((cp * ct * vps - sp * st * vth) * vph - sp * vps * vth)
        y2 = al2 + ct * vth * vph
        e0 = (cp * y0 + sp * y1) / ct
        im = self.inv_m
        return (
            (fx + g0) * im,
            (fy + g1) * im,
            (fz + g2) * im - self.gravity,
            e0,
            cp * y1 - sp * y0,
            y2 + st * e0,
        )

    def advance(self, plant, tau_m, duration: float) -> None:
        locks = self.locks = getattr(plant, "locks", self._no_locks)
        braked = any(lk is not None for lk in locks)
        tm = [float(v) for v in tau_m]
        plant.tau_m = np.array(tm)
        steps = max(1, int(round(duration / plant.dt)))
        h = duration / steps
        h2, h6 = h / 2, h / 6
        q = plant.q.tolist()
        v = plant.qd.tolist()
        t = plant.t
        f = self.deriv
        for _ in range(steps):
            a1 = f(t, q + v, tm)
            q2 = [qi + h2 * vi for qi, vi in zip(q, v)]
            v2 = [vi + h2 * ai for vi, ai in zip(v, a1)]
            a2 = f(t + h2, q2 + v2, tm)
            q3 = [qi + h2 * vi for qi, vi in zip(q, v2)]
            v3 = [vi + h2 * ai for vi, ai in zip(v, a2)]
            a3 = f(t + h2, q3 + v3, tm)
            q4 = [qi + h * vi for qi, vi in zip(q, v3)]
            v4 = [vi + h * ai for vi, ai in zip(v, a3)]
            a4 = f(t + h, q4 + v4, tm)
            q = [qi + h6 * (k1 + 2 * k2 + 2 * k3 + k4) for qi, k1, k2, k3, k4 in zip(q, v, v2, v3, v4)]
            v = [vi + h6 * (k1 + 2 * k2 + 2 * k3 + k4) for vi, k1, k2, k3, k4 in zip(v, a1, a2, a3, a4)]
            t += h
            if braked:
                plant.slip(q, t)
        plant.q, plant.qd, plant.t = np.array(q), np.array(v), t
        self.measure(plant, tm)

    def measure(self, plant, tm) -> None:
        """Plant.measure (tension and shaft speed at the present state) in floats."""
        x, y, z, ph, th, ps = plant.q.tolist()
        vx, vy, vz, vph, vth, vps = plant.qd.tolist()
        cos, sin = math.cos, math.sin
        cf, sf, ct, st, cp, sp = cos(ph), sin(ph), cos(th), sin(th), cos(ps), sin(ps)
        r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
        r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
        r20, r21, r22 = -st, ct * sf, ct * cf
        w0 = cp * ct * vph - sp * vth
        w1 = sp * ct * vph + cp * vth
        w2 = vps - st * vph
        rp, fk = self.rp, self.fk
        locks = getattr(plant, "locks", self._no_locks)
        tau_out, om_out, lengths = [], [], []
        slack = 0
        for i, (ax, ay, az, bx0, by0, bz0, fv, fc) in enumerate(self.pts):
            bx = r00 * bx0 + r01 * by0 + r02 * bz0
            by = r10 * bx0 + r11 * by0 + r12 * bz0
            bz = r20 * bx0 + r21 * by0 + r22 * bz0
            sx, sy, sz = bx + x - ax, by + y - ay, bz + z - az
            ln = math.sqrt(sx * sx + sy * sy + sz * sz)
            lengths.append(ln)
            inv = 1.0 / ln
            ux, uy, uz = sx * inv, sy * inv, sz * inv
            m0, m1, m2 = by * uz - bz * uy, bz * ux - bx * uz, bx * uy - by * ux
            ldot = ux * vx + uy * vy + uz * vz + m0 * w0 + m1 * w1 + m2 * w2
            omega = -ldot / rp
            lk = locks[i]
            if lk is None:
                tau = (tm[i] - (fv * omega + fc * math.tanh(fk * omega))) / rp
            else:
                tau = locked_tension(lk, ln, ldot, plant.t)
            if tau < 0.0:
                slack += 1
                tau = 0.0
            tau_out.append(tau)
            om_out.append(omega)
        plant.slack_events += slack
        plant.tau = np.array(tau_out)
        plant.omega = np.array(om_out)
        self.lengths = lengths  # cable lengths at plant.q (the drives' position feedback)
        self.lengths_q = (x, y, z, ph, th, ps)

    def wrench_error(self, plant, tm) -> float:
        """||J tau - G|| at rest (qd = 0) on the fixture with pulley torques tm (SimRobot.wrench_error); J from
        the plant's own geometry (Geometry.structure_matrix)."""
        J = plant.geometry.structure_matrix(plant.q)
        tau = np.maximum(np.asarray(tm, float) / self.rp, 0.0)  # omega = 0: no gearbox friction
        return float(np.linalg.norm(J @ tau - np.asarray(self.G)))
