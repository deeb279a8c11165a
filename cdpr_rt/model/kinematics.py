"""Kinematics of an n-cable robot: rotation (eq. 1), Euler-rate matrix (eq. 4), cable vectors, lengths,
the Jacobian J-bar (eqs. 2-3) and the structure matrix J (eq. 6).

Conventions (docs/architecture.md):
- spatial: q = [x, y, z, phi, theta, psi], R = Rz(psi) Ry(theta) Rx(phi) (eq. 1);
- planar:  q = [x, y, phi], rotation about z;
- s_i = B_i - A_i points from the base anchor to the end-effector attachment, u_i = s_i / l_i;
- J-bar rows are [u_i^T, (b_i x u_i)^T] with b_i = B_i - q_p (eq. 3), so ldot = J-bar [qdot_p; omega];
- the paper's Omega (eq. 4) maps Euler rates to the angular velocity in the *body* frame; J-bar uses vectors in
  the base frame, so the angular velocity must be in the base frame too: omega_A = R Omega eta_dot =: E eta_dot.
  (The extracted text writes omega = Omega eta_dot; the finite-difference test of the cable lengths decides.)
- J = -(J-bar Upsilon)^T with Upsilon = blkdiag(I3, E): the wrench of the cable tensions in generalized
  coordinates is J tau, and ldot = -J^T qdot.

All functions are pure. The `Geometry` methods with an ``out=`` argument fill preallocated arrays, for the
real-time path.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dposv


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """Eq. 1: R = Rz(psi) Ry(theta) Rx(phi), body -> base."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def omega_body(phi: float, theta: float) -> np.ndarray:
    """Eq. 4: Euler rates -> angular velocity in the body frame."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [1.0, 0.0, -st],
            [0.0, cf, ct * sf],
            [0.0, -sf, ct * cf],
        ]
    )


def euler_rate_matrix(phi: float, theta: float, psi: float) -> np.ndarray:
    """E(eta) with omega (base frame) = E eta_dot; E = R Omega."""
    cp, sp = math.cos(psi), math.sin(psi)
    ct, st = math.cos(theta), math.sin(theta)
    # columns: phi axis R_z R_y x, theta axis R_z y, psi axis z (closed form of R @ omega_body)
    return np.array(
        [
            [cp * ct, -sp, 0.0],
            [sp * ct, cp, 0.0],
            [-st, 0.0, 1.0],
        ]
    )


def euler_rate_matrix_dot(eta: np.ndarray, eta_dot: np.ndarray) -> np.ndarray:
    """Time derivative of E(eta) along eta_dot."""
    _, theta, psi = eta
    _, theta_d, psi_d = eta_dot
    cp, sp = math.cos(psi), math.sin(psi)
    ct, st = math.cos(theta), math.sin(theta)
    # columns of E: [cp ct, sp ct, -st], [-sp, cp, 0], [0, 0, 1]
    return np.array(
        [
            [-sp * ct * psi_d - cp * st * theta_d, -cp * psi_d, 0.0],
            [cp * ct * psi_d - sp * st * theta_d, -sp * psi_d, 0.0],
            [-ct * theta_d, 0.0, 0.0],
        ]
    )


class Geometry:
    """Anchor points A_i (base frame) and attachment points B_i (body frame) of an n-cable robot.

    ``dof`` is 3 (planar: points are 2-D) or 6 (spatial: points are 3-D).
    """

    def __init__(self, anchors, attachments):
        A = np.asarray(anchors, dtype=float)
        B = np.asarray(attachments, dtype=float)
        if A.ndim != 2 or A.shape != B.shape or A.shape[1] not in (2, 3):
            raise ValueError(f"anchors {A.shape} and attachments {B.shape} must both be (n, 2) or (n, 3)")
        self.A = A
        self.B = B
        self.n = A.shape[0]
        self.planar = A.shape[1] == 2
        self.dof = 3 if self.planar else 6
        if self.n <= self.dof:
            raise ValueError(f"a fully constrained robot needs more cables than DOF: {self.n} cables, {self.dof} DOF")
        # scalar copies for the real-time kernels
        if self.planar:
            self._pts = [(float(a[0]), float(a[1]), float(b[0]), float(b[1])) for a, b in zip(A, B)]
            self._rows = ([0.0] * self.n, [0.0] * self.n, [0.0] * self.n)
        else:
            self._pts = [tuple(float(v) for v in (*a, *b)) for a, b in zip(A, B)]
            self._rows = tuple([0.0] * self.n for _ in range(6))

    # ---- poses --------------------------------------------------------------------------------------------
    def rot(self, q) -> np.ndarray:
        if self.planar:
            c, s = math.cos(q[2]), math.sin(q[2])
            return np.array([[c, -s], [s, c]])
        return rotation(q[3], q[4], q[5])

    def attachments_world(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(B_i in the base frame, b_i = R B_i^body) as (n, d) arrays."""
        R = self.rot(q)
        b = self.B @ R.T
        p = np.asarray(q[:2] if self.planar else q[:3], dtype=float)
        return b + p, b

    def cable_vectors(self, q) -> np.ndarray:
        """s_i = B_i - A_i, shape (n, d)."""
        Bw, _ = self.attachments_world(q)
        return Bw - self.A

    def lengths(self, q) -> np.ndarray:
        return np.linalg.norm(self.cable_vectors(q), axis=1)

    # ---- Jacobians ----------------------------------------------------------------------------------------
    def jacobian_bar(self, q) -> np.ndarray:
        """J-bar (n x 6 spatial, n x 3 planar): ldot = J-bar [pdot; omega], omega in the base frame."""
        Bw, b = self.attachments_world(q)
        s = Bw - self.A
        u = s / np.linalg.norm(s, axis=1)[:, None]
        if self.planar:
            m = b[:, 0] * u[:, 1] - b[:, 1] * u[:, 0]
            return np.column_stack([u, m])
        return np.hstack([u, np.cross(b, u)])

    def upsilon(self, q) -> np.ndarray:
        if self.planar:
            return np.eye(3)
        U = np.eye(6)
        U[3:, 3:] = euler_rate_matrix(q[3], q[4], q[5])
        return U

    def structure_matrix_reference(self, q) -> np.ndarray:
        """Eq. 6 as written: J = -(J-bar Upsilon)^T, the reference of the kernels of :meth:`structure_matrix`."""
        return -(self.jacobian_bar(q) @ self.upsilon(q)).T

    def structure_matrix(self, q, out: np.ndarray | None = None) -> np.ndarray:
        """J (dof x n) of eq. 6: J tau is the generalized wrench of the cable tensions. Kernels for the loop and
        the plant, one per robot kind (tests/test_kernels.py ties both to :meth:`structure_matrix_reference`)."""
        if self.planar:
            return self._structure_planar(q, out)
        return self._structure_spatial(q, out)

    def _structure_spatial(self, q, out):
        # the spatial robot in Python floats (numpy's per-call cost dominates 3-vectors): per cable b = R B_i,
        # s = b + p - A_i, u = s / |s|, m = b x u, rows -u and -E^T m with E = [[cp ct, -sp, 0], [sp ct, cp, 0],
        # [-st, 0, 1]] (euler_rate_matrix)
        x, y, z, phi, theta, psi = q.tolist() if isinstance(q, np.ndarray) else q
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        # R = Rz(psi) Ry(theta) Rx(phi) (rotation)
        r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
        r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
        r20, r21, r22 = -st, ct * sf, ct * cf
        e00, e10 = cp * ct, sp * ct
        sqrt = math.sqrt
        j0, j1, j2, j3, j4, j5 = self._rows
        for i, (ax, ay, az, bx0, by0, bz0) in enumerate(self._pts):
            bx = r00 * bx0 + r01 * by0 + r02 * bz0
            by = r10 * bx0 + r11 * by0 + r12 * bz0
            bz = r20 * bx0 + r21 * by0 + r22 * bz0
            sx = bx + (x - ax)
            sy = by + (y - ay)
            sz = bz + (z - az)
            inv = 1.0 / sqrt(sx * sx + sy * sy + sz * sz)
            ux, uy, uz = sx * inv, sy * inv, sz * inv
            mx = by * uz - bz * uy
            my = bz * ux - bx * uz
            mz = bx * uy - by * ux
            j0[i] = -ux
            j1[i] = -uy
            j2[i] = -uz
            j3[i] = -(e00 * mx + e10 * my - st * mz)
            j4[i] = sp * mx - cp * my
            j5[i] = -mz
        if out is None:
            out = np.empty((6, self.n))
        out[:] = self._rows  # one conversion of the six lists
        return out

    def _structure_planar(self, q, out):
        # the planar robot in Python floats (numpy's per-call cost dominates 3 x n arrays)
        x, y, phi = q.tolist() if isinstance(q, np.ndarray) else q
        c, s_ = math.cos(phi), math.sin(phi)
        r0, r1, r2 = self._rows
        for i, (ax, ay, bx0, by0) in enumerate(self._pts):
            bx = bx0 * c - by0 * s_
            by = bx0 * s_ + by0 * c
            sx = bx + x - ax
            sy = by + y - ay
            inv = 1.0 / math.sqrt(sx * sx + sy * sy)
            ux, uy = sx * inv, sy * inv
            r0[i] = -ux
            r1[i] = -uy
            r2[i] = by * ux - bx * uy
        if out is None:
            out = np.empty((3, self.n))
        out[0] = r0
        out[1] = r1
        out[2] = r2
        return out

    def length_rates(self, q, qdot) -> np.ndarray:
        """ldot = -J^T qdot."""
        return -self.structure_matrix(q).T @ np.asarray(qdot, dtype=float)

    def velocity_from_length_rates(self, q, ldot, J: np.ndarray | None = None, out: np.ndarray | None = None):
        """qdot from the n cable length rates (winch encoders): the least-squares solution of -J^T qdot = ldot.

        n >= dof cables in a wrench-closure pose give J full row rank, so J J^T (dof x dof) is invertible; with
        n > dof the redundant rates are averaged in the least-squares sense (an encoder's noise is spread over
        the others instead of passing through). ``J``: the structure matrix at q if the caller already has it."""
        if J is None:
            J = self.structure_matrix(q)
        if not self.planar:
            sol = self._velocity_spatial(ldot, J)
        else:
            # the kernel, in Python floats: cheaper than np.linalg.solve on 3 x 3, and the same bit for bit on
            # every CPU (numpy's matmul sums in an order that depends on its SIMD path, so a TCG guest and the
            # host would differ in the last bit, and qdot is fed back)
            j0, j1, j2 = J.tolist()
            ld = ldot.tolist() if isinstance(ldot, np.ndarray) else ldot  # (a sequence of floats)
            r0 = r1 = r2 = a = b = c = e = f = i = 0.0
            for x0, x1, x2, lk in zip(j0, j1, j2, ld):  # rhs = -J ldot and A = J J^T in one pass
                r0 -= x0 * lk
                r1 -= x1 * lk
                r2 -= x2 * lk
                a += x0 * x0
                b += x0 * x1
                c += x0 * x2
                e += x1 * x1
                f += x1 * x2
                i += x2 * x2
            d, g, h = b, c, f
            # 3 x 3 by Cramer's rule
            c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
            det = a * c0 + b * c1 + c * c2
            if det == 0.0:
                raise np.linalg.LinAlgError("singular J J^T: the pose has no wrench closure")
            sol = (
                (r0 * c0 + b * (f * r2 - r1 * i) + c * (r1 * h - e * r2)) / det,
                (a * (r1 * i - f * r2) + r0 * c1 + c * (d * r2 - r1 * g)) / det,
                (a * (e * r2 - r1 * h) + b * (r1 * g - d * r2) + r0 * c2) / det,
            )
        if out is None:
            return sol
        out[:] = sol
        return out

    @staticmethod
    def _velocity_spatial(ldot, J: np.ndarray) -> np.ndarray:
        """The kernel of :meth:`velocity_from_length_rates` for the spatial robot: the same normal equations,
        J J^T symmetric positive definite, solved by one LAPACK Cholesky call (dposv) instead of
        np.linalg.solve's LU with its gufunc machinery, which costs several times the arithmetic of a 6 x 6.
        tests/test_kernels.py ties it to :meth:`velocity_from_length_rates_reference`."""
        rhs = J @ np.asarray(ldot, dtype=float)
        _, x, info = dposv(J @ J.T, rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise np.linalg.LinAlgError("singular J J^T: the pose has no wrench closure")
        return np.negative(x, out=x)

    @staticmethod
    def velocity_from_length_rates_reference(ldot, J: np.ndarray) -> np.ndarray:
        """The least-squares qdot of -J^T qdot = ldot by the normal equations, J J^T qdot = -J ldot (the
        reference of the planar kernel of :meth:`velocity_from_length_rates`, the solver of the spatial one)."""
        return np.linalg.solve(J @ J.T, -(J @ np.asarray(ldot, dtype=float)))
