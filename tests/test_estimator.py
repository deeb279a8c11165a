"""Vision estimator: prediction between frames, latency compensation, out-of-order and outlier rejection, angles
through +-pi, the ZYX singularity, and the planar filter pinned bit for bit."""

import hashlib
import math

import numpy as np
import pytest

from cdpr_rt.estimation.estimator import SINGULAR_MARGIN, PoseEstimator, PoseEstimatorReference


def circle(t):
    w = math.pi / 15
    return (
        np.array([0.25 * math.cos(w * t), 0.25 * math.sin(w * t) + 0.5, 0.0]),
        np.array([-0.25 * w * math.sin(w * t), 0.25 * w * math.cos(w * t), 0.0]),
    )


def test_tracks_the_circle_between_frames_with_latency_compensated():
    est = PoseEstimator(3, pose_std=1e-4)
    latency = 0.008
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


# ---- angles: the wrap through +-pi and the ZYX singularity ---------------------------------------------------
def wrapped(a):
    """An angle as a sensor reports it, in (-pi, pi]."""
    return math.pi - (math.pi - a) % (2 * math.pi)


def test_a_yaw_turning_through_pi_is_filtered_continuously_not_as_a_2pi_step():
    """psi turns at 0.5 rad/s from 2.9 rad through pi (reported: +3.14 ... then -3.14 ...), frames every 5 ms. The
    filter fuses every frame (no outlier, no re-initialisation), its angle follows the unwrapped truth within
    noise and its rate stays 0.5 rad/s; the other coordinates are untouched by the wrap."""
    rng = np.random.default_rng(3)
    est = PoseEstimator(6, pose_std=2e-4, accel_std=0.3, bounds=([-2, -2, 0, -3.2, -1, -3.2], [2, 2, 3, 3.2, 1, 3.2]))
    w, worst, worst_rate, crossed = 0.5, 0.0, 0.0, 0
    prev = None
    for k in range(400):  # 2 s: psi from 2.9 to 3.9 rad (unwrapped), reported from 2.9 to -2.38
        t = 0.005 * k
        truth = 2.9 + w * t
        z = np.array([0.1, 0.0, 1.5, 0.0, 0.0, wrapped(truth)]) + rng.normal(0.0, 2e-4, 6)
        if prev is not None and z[5] - prev < -6.0:
            crossed += 1
        prev = z[5]
        assert est.update(t, z), k
        if t > 0.5:
            q, v = est.predict(t + 0.002)
            worst = max(worst, abs(q[5] - (truth + w * 0.002)))
            worst_rate = max(worst_rate, abs(v[5] - w))
            assert abs(q[0] - 0.1) < 2e-3 and abs(v[0]) < 0.05
    assert crossed == 1  # the measurement did jump by -2 pi once
    assert est.rejected == 0 and est.frames == 400
    assert worst < 2e-3, worst
    assert worst_rate < 0.05, worst_rate
    q, _ = est.predict(2.0)
    assert q[5] == pytest.approx(2.9 + w * 2.0, abs=2e-3)  # 3.9 rad: the continuous angle, past pi


def test_one_frame_across_pi_is_an_innovation_of_its_own_size():
    """At rest at psi = pi - 0.001, a frame reporting -pi + 0.001 (0.002 rad away the short way) moves the state
    by a fraction of 0.002 rad towards pi + 0.001, never by 2 pi; the planar phi wraps the same way."""
    for dof, j in ((6, 5), (3, 2)):
        est = PoseEstimator(dof, pose_std=1e-3)
        z = np.zeros(dof)
        for k in range(50):
            z[j] = math.pi - 0.001
            est.update(0.005 * k, z)
        z[j] = -math.pi + 0.001
        assert est.update(0.25, z)
        q, _ = est.predict(0.25)
        assert math.pi - 0.001 < q[j] < math.pi + 0.001, q[j]
        assert est.rejected == 0


def test_a_real_move_across_pi_reinitialises_onto_the_continuous_branch():
    """A real 0.3 rad move of psi from 3.05 to 3.35 rad (reported as -2.93 rad): first refused as outliers, then
    re-initialised on after max_rejects frames in a row, at 3.35 rad (the state's branch), not at -2.93."""
    est = PoseEstimator(6, pose_std=1e-4, max_rejects=5)
    z = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 3.05])
    for k in range(40):
        est.update(0.005 * k, z)
    z[5] = wrapped(3.35)
    assert z[5] == pytest.approx(3.35 - 2 * math.pi)
    ok = [est.update(0.2 + 0.005 * k, z) for k in range(6)]
    assert ok[:4] == [False] * 4 and est.rejected == 5  # the fifth re-initialises the filter ...
    q, _ = est.predict(0.23)
    assert q[5] == pytest.approx(3.35, abs=1e-3)  # ... on the branch of the state it replaced


def test_frames_at_the_zyx_singularity_are_refused_and_counted_and_the_state_stays_regular():
    """theta -> pi/2: frames within SINGULAR_MARGIN of it are never fused (counted in ``singular``), so the filter
    keeps the last regular attitude (and its age grows, which the supervisor's vision_timeout sees); frames
    just inside the margin are fused. The reference filter refuses the same frames."""
    for cls in (PoseEstimator, PoseEstimatorReference):
        est = cls(6, pose_std=1e-3, accel_std=0.3)
        z = np.array([0.0, 0.0, 1.5, 0.2, 0.0, 0.1])
        t = 0.0
        for theta in np.linspace(0.0, math.pi / 2 - SINGULAR_MARGIN - 1e-3, 200):  # up to 1 mrad inside
            t += 0.005
            z[4] = theta
            assert est.update(t, z), theta
        q_last, _ = est.predict(t)
        q_last = q_last.copy()
        for theta in (math.pi / 2 - 0.04, math.pi / 2, math.pi / 2 + 0.01, -math.pi / 2):
            t += 0.005
            z[4] = theta
            z[3], z[5] = 2.0, -1.5  # garbage roll / yaw, as a sensor reports them there
            assert not est.update(t, z)
        assert est.singular == 4 and est.frames == 200
        assert est.age(t) == pytest.approx(0.02)
        q, _ = est.predict(est.t)
        np.testing.assert_allclose(q, q_last, atol=1e-12)  # nothing of the singular frames in the state
        assert abs(q[4]) < math.pi / 2 - SINGULAR_MARGIN


def test_the_planar_filter_is_bit_identical_to_its_pinned_output():
    """A seeded planar sequence (noise, an outlier every 89 frames, a real 0.3 m move re-initialising the filter)
    through the kernel and the reference: the sha256 of every prediction's float64 bytes is the pinned one, so
    any change to the planar arithmetic (the angle wrap included: an innovation inside [-pi, pi] is used as it
    is) shows here."""
    pinned = "4eb0407bea52632af659f5c7e69f5ac5954fc99dbd97916c3e2552b98fa048a1"
    for cls in (PoseEstimator, PoseEstimatorReference):
        rng = np.random.default_rng(11)
        est = cls(3, pose_std=5e-4, accel_std=0.3, bounds=([-2.0, -2.0, -1.5], [2.0, 2.0, 1.5]))
        h = hashlib.sha256()
        t = 0.0
        for k in range(4000):
            t += 0.005
            z = np.array([0.3 * np.cos(0.4 * t), 0.5 + 0.3 * np.sin(0.4 * t), 0.2 * np.sin(0.7 * t)])
            z += rng.normal(0.0, 5e-4, 3)
            if k % 89 == 5:
                z[2] += 0.1
            if 2000 <= k < 2007:
                z[0] += 0.3
            est.update(t, z)
            q, v = est.predict(t + 2e-3)
            h.update(q.tobytes())
            h.update(v.tobytes())
        assert h.hexdigest() == pinned, cls.__name__
        assert est.rejected > 40  # the outliers and the move were exercised
