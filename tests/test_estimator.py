"""Vision estimator: prediction between frames, latency compensation, out-of-order and outlier rejection."""

import math

import numpy as np

from cdpr_rt.estimation.estimator import PoseEstimator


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
