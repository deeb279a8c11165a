"""Dynamics of the end-effector, eq. 5 (spatial) and eqs. 88-90 (planar), and the regressor of eq. 9 / 91.

    M(q) qdd + C(q, qd) qd + G(q) + Fd qd + Fs(qd) + Td = J tau                                   (5)

Spatial: the body frame origin is the centre of mass, principal axes along the body axes, inertia
I_A = R diag(Ixx, Iyy, Izz) R^T in the base frame, omega = E(eta) eta_dot (base frame). With Upsilon = blkdiag(I3, E):

    M = blkdiag(m I3, E^T I_A E),    C = blkdiag(0, E^T I_A Edot + E^T [omega]x I_A E),    G = [0, 0, m g, 0, 0, 0]

This C satisfies Property 2 (Mdot - 2C skew-symmetric); the tests check it. Gravity acts along -z (spatial) and
-y (planar). Fs is Coulomb friction smoothed with tanh(qd / v_eps) so the model stays Lipschitz.

Parameter vector theta (Property 3): planar [m, I]; spatial [m, Ixx, Iyy, Izz]. The robot's own viscous and
Coulomb friction (Fd, Fs) are known constants (zero by default, as in the paper's planar example) and are added
outside the regressor by `friction()`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .kinematics import euler_rate_matrix, euler_rate_matrix_dot, rotation


def skew(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class RigidBody:
    """Mass properties of the end-effector (+ payload)."""

    dof: int
    mass: float
    inertia: np.ndarray  # planar: shape (1,), spatial: principal (3,)
    gravity: float = 9.81
    viscous: np.ndarray = field(default=None)  # Fd diagonal (dof,)
    coulomb: np.ndarray = field(default=None)  # Fs amplitude (dof,)
    coulomb_eps: float = 1e-2  # m/s or rad/s, tanh smoothing of Fs

    def __post_init__(self):
        self.inertia = np.atleast_1d(np.asarray(self.inertia, dtype=float))
        want = 1 if self.dof == 3 else 3
        if self.inertia.shape != (want,):
            raise ValueError(f"inertia must have {want} value(s) for dof={self.dof}, got {self.inertia.shape}")
        self.viscous = np.zeros(self.dof) if self.viscous is None else np.asarray(self.viscous, float)
        self.coulomb = np.zeros(self.dof) if self.coulomb is None else np.asarray(self.coulomb, float)

    @property
    def theta(self) -> np.ndarray:
        """The true parameter vector of Property 3."""
        return np.concatenate([[self.mass], self.inertia])

    @property
    def n_params(self) -> int:
        return 1 + self.inertia.size

    def with_theta(self, theta) -> RigidBody:
        return RigidBody(
            self.dof,
            float(theta[0]),
            np.asarray(theta[1:], float),
            self.gravity,
            self.viscous.copy(),
            self.coulomb.copy(),
            self.coulomb_eps,
        )


# ---- planar (eqs. 88-91) -------------------------------------------------------------------------------------


def planar_mass_matrix(body: RigidBody) -> np.ndarray:
    return np.diag([body.mass, body.mass, body.inertia[0]])


def planar_gravity(body: RigidBody) -> np.ndarray:
    return np.array([0.0, body.mass * body.gravity, 0.0])


def planar_regressor(qdd, g: float, out: np.ndarray | None = None) -> np.ndarray:
    """Eq. 91: Y_d = [[qdd_x, 0], [g + qdd_y, 0], [0, qdd_phi]]."""
    if out is None:
        out = np.zeros((3, 2))
    out[0, 0] = qdd[0]
    out[1, 0] = g + qdd[1]
    out[2, 1] = qdd[2]
    return out


# ---- spatial (eq. 5) -----------------------------------------------------------------------------------------


def _spatial_parts(body: RigidBody, q, qd):
    eta, eta_d = q[3:6], qd[3:6]
    R = rotation(*eta)
    E = euler_rate_matrix(*eta)
    Ed = euler_rate_matrix_dot(eta, eta_d)
    IA = (R * body.inertia) @ R.T
    w = E @ eta_d
    return R, E, Ed, IA, w


def spatial_mass_matrix(body: RigidBody, q) -> np.ndarray:
    E = euler_rate_matrix(*q[3:6])
    R = rotation(*q[3:6])
    IA = (R * body.inertia) @ R.T
    M = np.zeros((6, 6))
    M[:3, :3] = body.mass * np.eye(3)
    M[3:, 3:] = E.T @ IA @ E
    return M


def spatial_coriolis(body: RigidBody, q, qd) -> np.ndarray:
    _, E, Ed, IA, w = _spatial_parts(body, q, qd)
    C = np.zeros((6, 6))
    C[3:, 3:] = E.T @ IA @ Ed + E.T @ skew(w) @ IA @ E
    return C


def spatial_gravity(body: RigidBody) -> np.ndarray:
    return np.array([0.0, 0.0, body.mass * body.gravity, 0.0, 0.0, 0.0])


def spatial_regressor(q, qd, qdd, g: float) -> np.ndarray:
    """Y (6 x 4) with Y [m, Ixx, Iyy, Izz] = M qdd + C qd + G (eq. 9 without friction). The reference is
    M qdd + C qd + G of spatial_mass_matrix, spatial_coriolis, spatial_gravity (tests/test_kernels.py)."""
    Y = np.zeros((6, 4))
    Y[0, 0] = qdd[0]
    Y[1, 0] = qdd[1]
    Y[2, 0] = qdd[2] + g
    Y[3:, 1:] = np.reshape(spatial_regressor_rot(q, qd, qdd), (3, 3))
    return Y


def spatial_regressor_rot(q, qd, qdd) -> tuple:
    """The rotational block Y[3:6, 1:4] of :func:`spatial_regressor`, row by row as 9 Python floats (the
    translational block is [qdd_x, qdd_y, qdd_z + g] in column 0, the rest of Y is zero). Scalar code: numpy's
    per-call cost dominates 3-vectors. ``q``, ``qd``, ``qdd``: 6-sequences (only the angles are read)."""
    phi, theta, psi = q[3], q[4], q[5]
    pd, td, sd = qd[3], qd[4], qd[5]
    pdd, tdd, sdd = qdd[3], qdd[4], qdd[5]
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    # columns of R = Rz(psi) Ry(theta) Rx(phi) (kinematics.rotation)
    cols = (
        (cp * ct, sp * ct, -st),
        (cp * st * sf - sp * cf, sp * st * sf + cp * cf, ct * sf),
        (cp * st * cf + sp * sf, sp * st * cf - cp * sf, ct * cf),
    )
    # E = [[cp ct, -sp, 0], [sp ct, cp, 0], [-st, 0, 1]] (kinematics.euler_rate_matrix) and its time derivative
    e00, e01, e10, e11, e20 = cp * ct, -sp, sp * ct, cp, -st
    d00 = -sp * ct * sd - cp * st * td
    d01 = -cp * sd
    d10 = cp * ct * sd - sp * st * td
    d11 = -sp * sd
    d20 = -ct * td
    w0 = e00 * pd + e01 * td  # omega = E eta_dot (base frame)
    w1 = e10 * pd + e11 * td
    w2 = e20 * pd + sd
    a0 = (e00 * pdd + e01 * tdd) + (d00 * pd + d01 * td)  # alpha = E eta_ddot + Edot eta_dot
    a1 = (e10 * pdd + e11 * tdd) + (d10 * pd + d11 * td)
    a2 = (e20 * pdd + sdd) + d20 * pd
    y = [0.0] * 9
    for k, (x, yy, z) in enumerate(cols):
        # I_A = sum_k I_k r_k r_k^T  ->  I_A alpha + w x I_A w is linear in I_k
        ra = x * a0 + yy * a1 + z * a2
        rw = x * w0 + yy * w1 + z * w2
        vx, vy, vz = x * rw, yy * rw, z * rw
        c0 = x * ra + (w1 * vz - w2 * vy)
        c1 = yy * ra + (w2 * vx - w0 * vz)
        c2 = z * ra + (w0 * vy - w1 * vx)
        y[k] = e00 * c0 + e10 * c1 + e20 * c2  # E^T c
        y[3 + k] = e01 * c0 + e11 * c1
        y[6 + k] = c2
    return tuple(y)


# ---- common ----------------------------------------------------------------------------------------------------


def mass_matrix(body: RigidBody, q) -> np.ndarray:
    return planar_mass_matrix(body) if body.dof == 3 else spatial_mass_matrix(body, q)


def coriolis(body: RigidBody, q, qd) -> np.ndarray:
    return np.zeros((3, 3)) if body.dof == 3 else spatial_coriolis(body, q, qd)


def gravity(body: RigidBody, q=None) -> np.ndarray:
    return planar_gravity(body) if body.dof == 3 else spatial_gravity(body)


def friction(body: RigidBody, qd) -> np.ndarray:
    """Fd qd + Fs(qd) of eq. 5 (known robot friction; zero unless configured)."""
    qd = np.asarray(qd, float)
    return body.viscous * qd + body.coulomb * np.tanh(qd / body.coulomb_eps)


def regressor(body_dof: int, q, qd, qdd, g: float) -> np.ndarray:
    if body_dof == 3:
        return planar_regressor(qdd, g)
    return spatial_regressor(q, qd, qdd, g)


def inverse_dynamics(body: RigidBody, q, qd, qdd) -> np.ndarray:
    """M qdd + C qd + G + Fd qd + Fs (the left side of eq. 5 without Td)."""
    q, qd, qdd = (np.asarray(a, float) for a in (q, qd, qdd))
    if body.dof == 3:
        return planar_mass_matrix(body) @ qdd + planar_gravity(body) + friction(body, qd)
    return (
        spatial_mass_matrix(body, q) @ qdd
        + spatial_coriolis(body, q, qd) @ qd
        + spatial_gravity(body)
        + friction(body, qd)
    )


def forward_dynamics(body: RigidBody, q, qd, wrench) -> np.ndarray:
    """qdd from M qdd = wrench - C qd - G - F (wrench = J tau - Td)."""
    q, qd = np.asarray(q, float), np.asarray(qd, float)
    if body.dof == 3:
        rhs = wrench - planar_gravity(body) - friction(body, qd)
        return rhs / np.array([body.mass, body.mass, body.inertia[0]])
    return spatial_forward_dynamics(body, q, qd, wrench - friction(body, qd))


def spatial_forward_dynamics(body: RigidBody, q, qd, wrench) -> np.ndarray:
    """qdd for the spatial body, solved in angular-velocity coordinates (one 3x3 solve):
    the rotational rows of eq. 5 read E^T (I_A alpha + w x I_A w) = wrench_rot with alpha = E eta_dd + Edot eta_d.
    """
    eta, eta_d = q[3:6], qd[3:6]
    R = rotation(eta[0], eta[1], eta[2])
    E = euler_rate_matrix(eta[0], eta[1], eta[2])
    Ed = euler_rate_matrix_dot(eta, eta_d)
    IA = (R * body.inertia) @ R.T
    w = E @ eta_d
    moment = np.linalg.solve(E.T, wrench[3:])
    Iw = IA @ w
    gyro = np.array([w[1] * Iw[2] - w[2] * Iw[1], w[2] * Iw[0] - w[0] * Iw[2], w[0] * Iw[1] - w[1] * Iw[0]])
    alpha = np.linalg.solve(IA, moment - gyro)
    out = np.empty(6)
    out[:3] = wrench[:3] / body.mass
    out[2] -= body.gravity
    out[3:] = np.linalg.solve(E, alpha - Ed @ eta_d)
    return out
