"""Control laws: bounded outer-loop wrench, projection, adaptation signs, RISE and PID tension tracking."""

import math

import numpy as np
import pytest

from cdpr_rt.control.inner import PidInnerLoop, RiseInnerLoop, gearbox_friction
from cdpr_rt.control.outer import OuterLoop, projection

rng = np.random.default_rng(3)


def test_outer_wrench_is_bounded_for_errors_of_any_size(planar_rig):
    g = planar_rig.control["outer"]
    loop = OuterLoop(3, g, planar_rig.body.gravity)
    qd = np.array([0.0, 0.5, 0.0])
    qdd_max = 0.05
    # the bound of eq. 26: |Y_d theta_hat| + Kp + Kd + delta_max per coordinate
    ymax = np.array([qdd_max, planar_rig.body.gravity + qdd_max, qdd_max])
    bound = ymax * np.abs(g["theta_max"]).max() + g["kp"] + g["kd"] + g["delta_max"]
    worst = np.zeros(3)
    for scale in (1e-3, 1.0, 1e3, 1e8):
        for _ in range(200):
            q = qd + rng.normal(size=3) * scale
            qdot = rng.normal(size=3) * scale
            qdd_d = rng.uniform(-qdd_max, qdd_max, 3)
            w = loop.step(q, qdot, qd, np.zeros(3), qdd_d, 1e-3)
            assert np.all(np.isfinite(w))
            worst = np.maximum(worst, np.abs(w))
    assert np.all(worst <= bound), (worst, bound)
    # the estimates stayed in their box although the errors were huge
    assert np.all(loop.theta_hat >= g["theta_min"]) and np.all(loop.theta_hat <= g["theta_max"])
    assert 0.0 <= loop.delta_hat <= g["delta_max"]
    # and the bound is approached: the saturation is real, not an artefact of small errors
    assert worst[0] > 0.9 * (g["kp"][0] + g["kd"][0])


def test_robust_term_opposes_r_and_is_bounded_by_delta_hat(planar_rig):
    loop = OuterLoop(3, planar_rig.control["outer"], 9.81)
    for _ in range(50):
        q = np.array([0.0, 0.5, 0.0]) + rng.normal(size=3) * 0.1
        qdot = rng.normal(size=3)
        loop.step(q, qdot, np.array([0.0, 0.5, 0.0]), np.zeros(3), np.zeros(3), 1e-3)
        assert loop.u @ loop.r <= 0
        assert np.linalg.norm(loop.u) <= loop.delta_hat + 1e-12


def test_adaptation_moves_mass_estimate_the_right_way(planar_rig):
    # robot sagging below the desired pose (e_y < 0, r_y < 0): more weight needed -> mass estimate grows
    loop = OuterLoop(3, planar_rig.control["outer"], 9.81)
    m0 = loop.theta_hat[0]
    for _ in range(100):
        loop.step(np.array([0.0, 0.45, 0.0]), np.zeros(3), np.array([0.0, 0.5, 0.0]), np.zeros(3), np.zeros(3), 1e-3)
    assert loop.theta_hat[0] > m0
    loop.reset()
    for _ in range(100):
        loop.step(np.array([0.0, 0.55, 0.0]), np.zeros(3), np.array([0.0, 0.5, 0.0]), np.zeros(3), np.zeros(3), 1e-3)
    assert loop.theta_hat[0] < m0


def test_projection_is_continuous_and_keeps_the_box():
    lo, hi = np.array([0.0]), np.array([1.0])
    # outward updates vanish at the bound and are untouched inside
    assert abs(projection(np.array([1.0]), np.array([2.0]), lo, hi, 0.1)[0]) < 1e-12
    assert projection(np.array([0.5]), np.array([2.0]), lo, hi, 0.1)[0] == 2.0
    assert projection(np.array([1.0]), np.array([-2.0]), lo, hi, 0.1)[0] == -2.0  # inward is free
    assert abs(projection(np.array([0.0]), np.array([-2.0]), lo, hi, 0.1)[0]) < 1e-12
    # continuity in x across the band
    xs = np.linspace(0.85, 1.0, 301)
    ys = np.array([projection(np.array([x]), np.array([1.0]), lo, hi, 0.1)[0] for x in xs])
    assert np.abs(np.diff(ys)).max() < 0.02
    # leakage drives an unexcited estimate toward zero but never below the box
    x = np.array([0.2])
    for _ in range(100000):
        x += 1e-2 * projection(x, -x, lo, hi, 0.1)
    assert 0.0 <= x[0] < 0.02


def _static_actuator_loop(inner, tau_d_of_t, omega_of_t, fv_true, fc_true, rp, T=1e-3, steps=3000, noise=0.0):
    """Closed loop with the eq.-13 actuator: tau = (tau_m - tau_g(omega)) / rp, tau_m held for one period."""
    n = inner.n
    # held from before: feedforward with the friction compensation, as the inner loop itself would start
    tau_m = rp * tau_d_of_t(0.0) + gearbox_friction(omega_of_t(0.0), inner.cv, inner.cc, 10.0)
    err = []
    for k in range(steps):
        t = k * T
        omega = omega_of_t(t)
        tau = (tau_m - gearbox_friction(omega, fv_true, fc_true, 10.0)) / rp
        meas = tau + (rng.normal(0, noise, n) if noise else 0.0)
        tau_m = inner.step(meas, tau_d_of_t(t), omega, T).copy()
        err.append(tau - tau_d_of_t(t))
    return np.array(err)


def test_rise_tracks_a_tension_step_through_the_friction_error():
    n, rp = 4, 0.04
    inner = RiseInnerLoop(n, rp, ks=5, kr=1, alpha2=3, comp_viscous=0.5, comp_coulomb=0.5)
    step = lambda t: np.full(n, 20.0) + (30.0 if t >= 2.0 else 0.0)
    omega = lambda t: np.full(n, 1.5)  # constant shaft speed: friction error 0.5*1.5 + 0.5*tanh(15) = 1.25 N m
    err = _static_actuator_loop(inner, step, omega, 1.0, 1.0, rp, steps=4000)
    fric_err_tension = (0.5 * 1.5 + 0.5 * math.tanh(15)) / rp  # 31.25 N of tension if uncompensated
    assert abs(err[0]).max() == pytest.approx(fric_err_tension, rel=0.01)
    # the initial error is removed exponentially at about alpha2 (the (ks+1) e(0) term of eq. 63 makes
    # int chi carry a ramp that the integral nu must cancel): below 10 % in 1 s, below 0.1 % in 2 s
    assert np.abs(err[1000]).max() < 0.1 * fric_err_tension
    assert np.abs(err[1999]).max() < 1e-3 * fric_err_tension
    # the 30 N step at 2 s: one sample of error from the held torque, then fast
    assert np.abs(err[2000]).max() == pytest.approx(30.0, abs=0.5)
    assert np.abs(err[2020:]).max() < 0.5
    assert np.abs(err[2500:]).max() < 1e-2


def test_pid_tracks_the_same_step_and_both_loops_reject_a_friction_reversal():
    n, rp = 4, 0.04
    tau_d = lambda t: np.full(n, 40.0)
    omega = lambda t: np.full(n, 1.0 if math.sin(2 * math.pi * t) >= 0 else -1.0)  # reversal every 0.5 s
    res = {}
    for name, inner in (
        ("rise", RiseInnerLoop(n, rp, 5, 1, 3, 0.5, 0.5)),
        ("pid", PidInnerLoop(n, rp, 0.2, 150.0, 0.0, 100.0, 200.0, 0.5, 0.5)),
    ):
        err = _static_actuator_loop(inner, tau_d, omega, 1.0, 1.0, rp, steps=3000)
        res[name] = np.sqrt(np.mean(err[1000:] ** 2))
        # each reversal jumps the friction error by 2 (0.5 + 0.5 tanh 10) / r_p = 50 N of tension; the held
        # torque makes the first sample's error 100 N. Both loops are back under 1.5 N within 0.1 s.
        for k0 in (1000, 1500, 2000, 2500):
            assert np.abs(err[k0 + 1]).max() > 50, name
            assert np.abs(err[k0 + 100 : k0 + 490]).max() < 1.5, name
        res[name + "_tail"] = np.abs(err[1100:1490]).max()
    # measured, not the paper's words: with the static actuator of eq. 13 the Table-1 RISE keeps a slow tail
    # (its sign-integral nu winds up at each reversal) that the integral-only PID does not have
    assert res["pid_tail"] < 0.1 < res["rise_tail"]
    assert res["rise"] < 10 and res["pid"] < 10
