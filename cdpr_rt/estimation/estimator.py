"""Pose and velocity at the control instant from a vision feed that arrives at 100-250 Hz with latency.

Per coordinate a constant-velocity Kalman filter (state [q, qdot]) runs on the *capture* time of each frame:
a frame captured at t_c is fused at t_c (latency compensation: its age is known from the capture stamp), and at
every control cycle the state is predicted forward to the cycle time t (prediction between frames). A frame
older than the newest fused one (out of order) is ignored; a frame whose innovation is beyond `gate` standard
deviations is rejected and counted (an outlier or a jump), unless `max_rejects` in a row were rejected, in which
case the filter re-initialises on it. A frame outside `bounds` (the box a real pose lies in) is never fused nor
re-initialised on (counted in `implausible`), nor is one captured after `t_now` + `max_future` when the caller
passes the present time: the filter's state then never leaves the rig's workspace, and its age never goes
negative by more than `max_future`.

Per coordinate, with frame interval dt, process noise intensity qa and measurement variance r:

    predict   q <- q + dt v,   P <- F P F^T + qa [[dt^3/3, dt^2/2], [dt^2/2, dt]],   F = [[1, dt], [0, 1]]
    gate      (z - q)^2 > gate^2 S,   S = P00 + r
    update    K = [P00, P10] / S,   [q, v] <- [q, v] + K (z - q),   P <- (I - K [1, 0]) P

Angles (planar: phi; spatial: the ZYX Euler angles phi, theta, psi, R = Rz(psi) Ry(theta) Rx(phi)) are
filtered like the positions, one independent filter per angle, so qdot holds the Euler rates the control law
takes (it maps them to the angular velocity itself, docs/architecture.md "Conventions"). Two things differ:

- wrap: a sensor reports each angle in (-pi, pi], so a platform turning through +-pi reports a 2 pi step. The
  innovation of an angle is wrapped into [-pi, pi] (``math.remainder(z - q, 2 pi)``), and so is a
  re-initialisation after ``max_rejects`` (onto the branch of the state it replaces): the filter's angle is
  continuous (unwrapped), and the pose it predicts may leave (-pi, pi] by the turn it followed. An innovation
  already inside [-pi, pi] is used as it is (the same floating-point numbers as without the wrap).
- singular attitude (spatial): at theta = +-pi/2 the ZYX angles are undefined (only phi -+ psi is) and the
  Euler-rate map E(eta) loses rank; near it a small rotation moves phi and psi by ~ 1 / cos(theta). A frame with
  |theta| > pi/2 - ``singular_margin`` is never fused nor re-initialised on (counted in ``singular``): the state
  keeps the last regular attitude and its age grows, and the supervisor's attitude limit
  (``[safety] max_tilt`` < pi/2 - singular_margin, cdpr_rt/safety/supervisor.py) faults before a platform gets
  there.

Pure: no clock; times come in as arguments.
"""

from __future__ import annotations

import math

import numpy as np

TAU = 2.0 * math.pi
#: rad: a spatial frame with |theta| beyond pi/2 - this is refused as singular (1 / cos(theta) = 20 there)
SINGULAR_MARGIN = 0.05


def angle_indices(dof: int) -> tuple[int, ...]:
    """The angle coordinates of a pose: planar (x, y, phi): (2,); spatial (x, y, z, phi, theta, psi): (3, 4, 5)."""
    return (2,) if dof == 3 else (3, 4, 5) if dof == 6 else ()


class PoseEstimator:
    """The kernel: the filter with its state in Python floats, one list entry per coordinate (numpy's per-call
    cost dominates on 3- to 6-element arrays). :class:`PoseEstimatorReference` below is the same filter in
    numpy; tests/test_kernels.py ties the two."""

    def __init__(
        self,
        dof: int,
        *,
        pose_std: float = 1e-3,
        accel_std: float = 2.0,
        gate: float = 8.0,
        max_rejects: int = 5,
        bounds=None,
        max_future: float = 0.01,
        singular_margin: float = SINGULAR_MARGIN,
    ):
        self.dof = dof
        self.angles = angle_indices(dof)
        self._is_angle = [j in self.angles for j in range(dof)]
        # the index of a spatial pose's pitch theta (None: planar, no singularity) and the largest |theta| fused
        self.pitch = 4 if dof == 6 else None
        self.pitch_limit = math.pi / 2 - float(singular_margin)
        self.bounds = (
            None if bounds is None else ([float(x) for x in bounds[0]][:dof], [float(x) for x in bounds[1]][:dof])
        )
        self.max_future = float(max_future)
        self.r = pose_std**2  # measurement variance (m^2, rad^2)
        self.qa = accel_std**2  # white-acceleration process noise intensity
        self.gate = gate
        self.max_rejects = max_rejects
        self._out_q = np.zeros(dof)
        self._out_qd = np.zeros(dof)
        self.reset()

    def reset(self):
        self.initialised = False
        self.t = -math.inf  # time of the fused state
        n = self.dof
        self._q = [0.0] * n
        self._v = [0.0] * n
        self._p00 = [0.0] * n  # covariance of [q, qdot] per coordinate (symmetric 2 x 2)
        self._p01 = [0.0] * n
        self._p11 = [0.0] * n
        self.frames = 0
        self.rejected = 0
        self.out_of_order = 0
        self.implausible = 0
        self.singular = 0
        self._rejects_in_row = 0
        self._branch = None  # the state's angles a re-initialisation unwraps onto (set by _reject)

    @property
    def P(self) -> np.ndarray:
        """Covariance per coordinate, shape (dof, 2, 2)."""
        return np.array([[[a, b], [b, c]] for a, b, c in zip(self._p00, self._p01, self._p11)])

    def _reject(self, t_capture: float, z) -> bool:
        """Count an outlier (the state stays predicted to t_capture); after max_rejects in a row the filter
        re-initialises on the frame (a real move, not an outlier). Returns False (the frame was not fused)."""
        self._rejects_in_row += 1
        self.rejected += 1
        self.t = t_capture
        if self._rejects_in_row >= self.max_rejects:
            self._branch = self._state_q()
            self.initialised = False
            self._rejects_in_row = 0
            self.update(t_capture, z)
        return False

    def _state_q(self) -> list:
        return list(self._q)

    def _plausible(self, t_capture: float, z: list, t_now: float | None) -> bool:
        """The frame's checks before the filter sees it: finite, not from the future, inside the bounds, not at
        the singular attitude. False: refused and counted."""
        if not all(map(math.isfinite, z)) or not math.isfinite(t_capture):
            self.rejected += 1
            return False
        if t_now is not None and t_capture - t_now > self.max_future:
            self.implausible += 1
            return False
        b = self.bounds
        if b is not None:
            for zi, lo, hi in zip(z, b[0], b[1]):
                if not lo <= zi <= hi:
                    self.implausible += 1
                    return False
        if self.pitch is not None and abs(z[self.pitch]) > self.pitch_limit:
            self.singular += 1
            return False
        return True

    def _unwrap_onto(self, z: list) -> list:
        """z with each angle moved by whole turns onto the branch of the state being replaced (after a
        re-initialisation on a real move: the pose stays continuous through +-pi)."""
        ref, self._branch = self._branch, None
        if ref is not None:
            for j in self.angles:
                d = z[j] - ref[j]
                if d > math.pi or d < -math.pi:
                    z[j] = ref[j] + math.remainder(d, TAU)
        return z

    def update(self, t_capture: float, pose, t_now: float | None = None) -> bool:
        """Fuse one vision frame (capture time on the controller's clock; ``t_now``: the present time, if
        known, for the future check). Returns False if it was ignored."""
        n = self.dof
        z = pose.tolist()[:n] if isinstance(pose, np.ndarray) else [float(x) for x in pose][:n]
        if not self._plausible(t_capture, z, t_now):
            return False
        if not self.initialised:
            # first frame: position known to the sensor noise, velocity unknown (1 m/s standard deviation)
            self._q = self._unwrap_onto(z)
            self._v = [0.0] * n
            self._p00 = [self.r] * n
            self._p01 = [0.0] * n
            self._p11 = [1.0] * n
            self.t = t_capture
            self.initialised = True
            self.frames += 1
            return True
        dt = t_capture - self.t
        if dt <= 0:
            self.out_of_order += 1
            return False
        qa, r, g2 = self.qa, self.r, self.gate**2
        a00, a01, a11 = qa * dt**3 / 3, qa * dt**2 / 2, qa * dt
        qp, n00, n01, n11, innov, S = [], [], [], [], [], []
        outlier = False
        pi = math.pi
        for qi, vi, p00, p01, p11, zi, ang in zip(self._q, self._v, self._p00, self._p01, self._p11, z, self._is_angle):
            # predict to the capture time (constant velocity, white acceleration)
            qi += dt * vi
            m00 = p00 + dt * (2 * p01 + dt * p11) + a00
            m01 = p01 + dt * p11 + a01
            m11 = p11 + a11
            d = zi - qi
            if ang and (d > pi or d < -pi):
                d = math.remainder(d, TAU)  # an angle through +-pi: the innovation, not a 2 pi step
            s = m00 + r
            if d * d > g2 * s:
                outlier = True
            qp.append(qi)
            n00.append(m00)
            n01.append(m01)
            n11.append(m11)
            innov.append(d)
            S.append(s)
        if outlier:
            # the prediction is kept (as a fused state with no measurement at this time)
            self._q, self._p00, self._p01, self._p11 = qp, n00, n01, n11
            return self._reject(t_capture, z)
        self._rejects_in_row = 0
        q_new, v_new, p00_new, p01_new, p11_new = [], [], [], [], []
        for qi, vi, m00, m01, m11, d, s in zip(qp, self._v, n00, n01, n11, innov, S):
            k0 = m00 / s
            k1 = m01 / s
            q_new.append(qi + k0 * d)
            v_new.append(vi + k1 * d)
            p00_new.append((1 - k0) * m00)
            p01_new.append((1 - k0) * m01)
            p11_new.append(m11 - k1 * m01)
        self._q, self._v, self._p00, self._p01, self._p11 = q_new, v_new, p00_new, p01_new, p11_new
        self.t = t_capture
        self.frames += 1
        return True

    def predict(self, t: float, q_out: np.ndarray | None = None):
        """(q, qdot) at time t (>= the last fused capture time: prediction between frames). The arrays are
        internal and overwritten by the next call; with ``q_out`` the pose goes into the caller's array instead
        (the loop's own q: one copy less), which is returned in its place."""
        dt = t - self.t
        q = self._out_q if q_out is None else q_out
        q[:] = [qi + dt * vi for qi, vi in zip(self._q, self._v)]
        self._out_qd[:] = self._v
        return q, self._out_qd

    def age(self, t: float) -> float:
        return t - self.t


class PoseEstimatorReference(PoseEstimator):
    """The same filter in numpy arrays (q, qdot (dof,), P (dof, 2, 2)): the reference of :class:`PoseEstimator`.
    It shares the parameters, the counters and the outlier rule (`_reject`) of the kernel."""

    P = None  # an array attribute here, not the kernel's read-only view

    def reset(self):
        self.initialised = False
        self.t = -math.inf
        self.q = np.zeros(self.dof)
        self.qdot = np.zeros(self.dof)
        self.P = np.zeros((self.dof, 2, 2))
        self.frames = 0
        self.rejected = 0
        self.out_of_order = 0
        self.implausible = 0
        self.singular = 0
        self._rejects_in_row = 0
        self._branch = None

    def _state_q(self) -> list:
        return self.q.tolist()

    def update(self, t_capture: float, pose, t_now: float | None = None) -> bool:
        z = np.asarray(pose, float)[: self.dof]
        if not (np.all(np.isfinite(z)) and math.isfinite(t_capture)):
            self.rejected += 1
            return False
        if t_now is not None and t_capture - t_now > self.max_future:
            self.implausible += 1
            return False
        if self.bounds is not None and not np.all(
            (np.asarray(self.bounds[0]) <= z) & (z <= np.asarray(self.bounds[1]))
        ):
            self.implausible += 1
            return False
        if self.pitch is not None and abs(z[self.pitch]) > self.pitch_limit:
            self.singular += 1
            return False
        if not self.initialised:
            if self._branch is not None:
                ref = np.asarray(self._branch)
                self._branch = None
                z = z.copy()
                ang = list(self.angles)
                d = z[ang] - ref[ang]
                far = np.abs(d) > math.pi
                z[ang] = np.where(far, ref[ang] + np.remainder(d + math.pi, TAU) - math.pi, z[ang])
            self.q[:] = z
            self.qdot[:] = 0.0
            self.P[:] = 0.0
            self.P[:, 0, 0] = self.r
            self.P[:, 1, 1] = 1.0
            self.t = t_capture
            self.initialised = True
            self.frames += 1
            return True
        dt = t_capture - self.t
        if dt <= 0:
            self.out_of_order += 1
            return False
        P, qa = self.P, self.qa
        self.q += dt * self.qdot  # predict
        p00, p01, p11 = P[:, 0, 0].copy(), P[:, 0, 1].copy(), P[:, 1, 1].copy()
        P[:, 0, 0] = p00 + dt * (2 * p01 + dt * p11) + qa * dt**3 / 3
        P[:, 0, 1] = P[:, 1, 0] = p01 + dt * p11 + qa * dt**2 / 2
        P[:, 1, 1] = p11 + qa * dt
        innov = z - self.q
        ang = list(self.angles)
        d = innov[ang]
        far = np.abs(d) > math.pi
        if far.any():  # an angle through +-pi: the innovation, not a 2 pi step
            innov[ang] = np.where(far, np.remainder(d + math.pi, TAU) - math.pi, d)
        S = P[:, 0, 0] + self.r
        if np.any(innov * innov > (self.gate**2) * S):  # gate
            return self._reject(t_capture, z)
        self._rejects_in_row = 0
        K0 = P[:, 0, 0] / S  # update
        K1 = P[:, 1, 0] / S
        self.q += K0 * innov
        self.qdot += K1 * innov
        p00, p01, p11 = P[:, 0, 0].copy(), P[:, 0, 1].copy(), P[:, 1, 1].copy()
        P[:, 0, 0] = (1 - K0) * p00
        P[:, 0, 1] = P[:, 1, 0] = (1 - K0) * p01
        P[:, 1, 1] = p11 - K1 * p01
        self.t = t_capture
        self.frames += 1
        return True

    def predict(self, t: float, q_out: np.ndarray | None = None):
        q = self._out_q if q_out is None else q_out
        q[:] = self.q + (t - self.t) * self.qdot
        self._out_qd[:] = self.qdot
        return q, self._out_qd
