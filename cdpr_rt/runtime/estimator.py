"""Pose and velocity at the control instant from a vision feed that arrives at 100-250 Hz with latency.

Per coordinate a constant-velocity Kalman filter (state [q, qdot]) runs on the *capture* time of each frame:
a frame captured at t_c is fused at t_c (latency compensation: its age is known from the capture stamp), and at
every control cycle the state is predicted forward to the cycle time t (prediction between frames). A frame
older than the newest fused one (out of order) is ignored; a frame whose innovation is beyond `gate` standard
deviations is rejected and counted (an outlier or a jump), unless `max_rejects` in a row were rejected, in which
case the filter re-initialises on it.

Pure: no clock; times come in as arguments. Angles are not wrapped (the workspace of a CDPR keeps them small).
"""
from __future__ import annotations

import math

import numpy as np


class PoseEstimator:
    def __init__(self, dof: int, *, pose_std: float = 1e-3, accel_std: float = 2.0, gate: float = 8.0,
                 max_rejects: int = 5):
        self.dof = dof
        self.r = pose_std ** 2          # measurement variance (m^2, rad^2)
        self.qa = accel_std ** 2        # white-acceleration process noise intensity
        self.gate = gate
        self.max_rejects = max_rejects
        self.q = np.zeros(dof)
        self.qdot = np.zeros(dof)
        self._out_q = np.zeros(dof)
        self._out_qd = np.zeros(dof)
        self.reset()

    def reset(self):
        self.initialised = False
        self.t = -math.inf               # time of the fused state
        self.P = np.zeros((self.dof, 2, 2))
        self.frames = 0
        self.rejected = 0
        self.out_of_order = 0
        self._rejects_in_row = 0

    def _predict_cov(self, dt: float):
        P = self.P
        qa = self.qa
        p00, p01, p11 = P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]
        n00 = p00 + dt * (2 * p01 + dt * p11) + qa * dt ** 3 / 3
        n01 = p01 + dt * p11 + qa * dt ** 2 / 2
        n11 = p11 + qa * dt
        P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = n00, n01, n01, n11

    def update(self, t_capture: float, pose) -> bool:
        """Fuse one vision frame (capture time on the controller's clock). Returns False if it was ignored."""
        z = np.asarray(pose, float)[: self.dof]
        if not np.all(np.isfinite(z)):
            self.rejected += 1
            return False
        if not self.initialised:
            # first frame: position known to the sensor noise, velocity unknown (1 m/s standard deviation)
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
        self.q += dt * self.qdot
        self._predict_cov(dt)
        innov = z - self.q
        S = self.P[:, 0, 0] + self.r
        if np.any(innov * innov > (self.gate ** 2) * S):
            self._rejects_in_row += 1
            self.rejected += 1
            self.t = t_capture
            if self._rejects_in_row >= self.max_rejects:
                self.initialised = False
                self._rejects_in_row = 0
                self.update(t_capture, z)
            return False
        self._rejects_in_row = 0
        K0 = self.P[:, 0, 0] / S
        K1 = self.P[:, 1, 0] / S
        self.q += K0 * innov
        self.qdot += K1 * innov
        p00, p01, p11 = self.P[:, 0, 0].copy(), self.P[:, 0, 1].copy(), self.P[:, 1, 1].copy()
        self.P[:, 0, 0] = (1 - K0) * p00
        self.P[:, 0, 1] = self.P[:, 1, 0] = (1 - K0) * p01
        self.P[:, 1, 1] = p11 - K1 * p01
        self.t = t_capture
        self.frames += 1
        return True

    def predict(self, t: float):
        """(q, qdot) at time t (>= the last fused capture time: prediction between frames)."""
        dt = t - self.t
        np.multiply(self.qdot, dt, out=self._out_q)
        self._out_q += self.q
        self._out_qd[:] = self.qdot
        return self._out_q, self._out_qd

    def age(self, t: float) -> float:
        return t - self.t
