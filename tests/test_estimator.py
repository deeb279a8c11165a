"""Vision estimator: prediction between frames, latency compensation, out-of-order and outlier rejection."""
import math

import numpy as np

from cdpr_rt.estimation.estimator import PoseEstimator


def circle(t):
    w = math.pi / 15
    return (np.array([0.25 * math.cos(w * t), 0.25 * math.sin(w * t) + 0.5, 0.0]),
            np.array([-0.25 * w * math.sin(w * t), 0.25 * w * math.cos(w * t), 0.0]))


def test_tracks_the_circle_between_frames_with_latency_compensated():
    est = PoseEstimator(3, pose_std=1e-4)
    rate, latency = 200.0, 0.008
    worst_q, worst_v = 0.0, 0.0
    for k in range(5000):  # 5 s at 1 kHz
        t = k * 1e-3
        # a frame captured at t_c arrives `latency` later
        if k % 5 == 0 and t >= latency:
            tc = t - latency
            est.update(tc, circle(tc)[0])
        if t > 1.0:
            q, v = est.predict(t)
            qt, vt = circle(t)
            worst_q = max(worst_q, np.abs(q - qt).max())
            worst_v = max(worst_v, np.abs(v - vt).max())
    # the ideal sensor: errors come only from the constant-velocity model over latency + frame gap (13 ms)
    assert worst_q < 2e-4
    assert worst_v < 2e-3
    # without the prediction (holding the last frame) the error would be speed x 13 ms ~ 0.7 mm
    assert worst_q < 0.25 * 0.0524 * 0.013


def test_out_of_order_and_outliers_are_ignored_and_counted():
    est = PoseEstimator(3, pose_std=1e-3)
    for k in range(50):
        est.update(k * 0.005, np.array([0.0, 0.5, 0.0]))
    assert not est.update(0.1, np.array([0.0, 0.5, 0.0]))  # older than the newest
    assert est.out_of_order == 1
    assert not est.update(0.3, np.array([0.5, 0.5, 0.0]))  # a 0.5 m jump
    assert est.rejected == 1
    q, _ = est.predict(0.3)
    assert abs(q[0]) < 1e-3
    assert not est.update(0.31, np.array([np.nan, 0.5, 0.0]))
    # a real move (five frames in a row agree) re-initialises the filter on it
    for k in range(6):
        est.update(0.32 + 0.005 * k, np.array([0.2, 0.5, 0.0]))
    q, _ = est.predict(0.36)
    assert abs(q[0] - 0.2) < 1e-3


# ---- the scalar estimator against its vectorised form -----------------------------------------------------
class _VectorisedEstimator(PoseEstimator):
    """The numpy form of the estimator, kept as the reference for the scalar one; it shares only the
    parameters of PoseEstimator.__init__ (its q, qdot, P are plain arrays here)."""

    P = None                 # an attribute here, not PoseEstimator's read-only view

    def reset(self):
        self.initialised = False
        self.t = -math.inf               # time of the fused state
        self.q = np.zeros(self.dof)
        self.qdot = np.zeros(self.dof)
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
            return self._reject(t_capture, z)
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


def test_scalar_estimator_matches_the_vectorised_form():
    """The loop's estimator keeps its state in Python floats for speed; the same frames through the numpy form
    (the filter as first written) give the same estimates, through outliers, out-of-order frames, a NaN frame
    and a re-initialisation, for the planar and the spatial pose."""
    rng = np.random.default_rng(7)
    for dof in (3, 6):
        a = PoseEstimator(dof, pose_std=5e-4, accel_std=0.3)
        b = _VectorisedEstimator(dof, pose_std=5e-4, accel_std=0.3)
        t, worst = 0.0, 0.0
        events = {"ok": 0, "rejected": 0}
        for k in range(3000):
            t += 0.005
            z = 0.1 * np.sin(0.3 * t + np.arange(dof)) + rng.normal(0.0, 5e-4, dof)
            tc = t
            if k % 97 == 13:
                z[k % dof] += 0.05                          # an outlier
            if k % 211 == 50:
                tc = t - 0.02                               # out of order
            if k % 503 == 7:
                z[0] = np.nan
            if 1500 <= k < 1507:
                z += 0.2                                    # a real jump: re-initialised after max_rejects
            ra, rb = a.update(tc, z), b.update(tc, z)
            assert ra == rb
            events["ok" if ra else "rejected"] += 1
            for tp in (t + 1e-3, t + 3e-3):
                qa, va = a.predict(tp)
                qb, vb = b.predict(tp)
                worst = max(worst, float(np.abs(qa - qb).max()), float(np.abs(va - vb).max()))
            assert (a.frames, a.rejected, a.out_of_order) == (b.frames, b.rejected, b.out_of_order)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-15)
        assert worst < 1e-12
        assert events["rejected"] > 30 and a.out_of_order > 5 and a.rejected > 30
