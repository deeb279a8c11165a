"""The simulated robot's fast plant kernels against the reference Plant (cdpr_rt/sim/plant.py): the spatial one
here (the planar one, PlanarStepper, is tied to Plant in tests/test_sim_robot.py). No timing: numbers only."""

from __future__ import annotations

import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.control.tension import make_solver
from cdpr_rt.sim.plant import SpatialStepper
from sim_bus.sim_robot.brakes import BrakedPlant, brake_options
from tests.conftest import CONFIG


def test_spatial_stepper_equals_plant_over_a_second_of_random_torques_and_a_brake():
    """SpatialStepper (the fast kernel) against Plant (the reference, here the braked plant of the simulated
    robot) on the 8-cable spatial rig: 1 s of periods with a PD wrench towards a 5 cm circle in x-y plus a small
    turn about z, plus a random wrench, distributed by the closed-form tension solver from the reference's state,
    each torque scaled by a random factor in [0.8, 1.2] and one cable now and then pushed slack; for the last
    0.2 s cable 3's brake is locked on both plants (its tension then follows the cable's stretch, the brake
    slipping if loaded beyond its hold). Both integrate the same equations with the same RK4 steps, so they differ
    only by the order of floating-point operations (numpy products and LU solves against closed-form scalars):
    a few ulp per evaluation, and the closed loop is stable, so the differences do not grow exponentially. Summed
    without cancellation over the n = 2000 RK4 steps they stay below n * eps * scale: the pose in m and rad, the
    velocity in m/s and rad/s at scale 1, the tensions at the run's largest tension times 100 (the locked cable's
    stiffness, EA / l ~ 1e5 N/m, turns a pose difference into 1e5 times the tension difference), the shaft speeds
    at 1 / r_p. Any difference of equations (a gyroscopic term, the Euler-rate map, a friction term, a stage time,
    the slack rule) is orders above them."""
    rig = load_rig(CONFIG / "sim_spatial8.toml")
    brakes = brake_options(rig)
    a, b = BrakedPlant(rig, brakes), BrakedPlant(rig, brakes)
    st = SpatialStepper(b)
    q0 = a.q.copy()
    solver = make_solver("closed_form", 6, rig.n, rig.tension["t_min"], rig.tension["t_max"])
    G = np.array([0.0, 0.0, a.body.mass * a.body.gravity, 0.0, 0.0, 0.0])
    kp = np.array([2000.0, 2000.0, 2000.0, 50.0, 50.0, 50.0])
    kd = np.array([150.0, 150.0, 150.0, 5.0, 5.0, 5.0])
    rng = np.random.default_rng(11)
    T = rig.control["period"]
    n = int(round(1.0 / T))
    dq = dqd = dtau = domega = tmax = 0.0
    turned = 0.0
    for k in range(n):
        if k == 800:
            a.lock(2)
            b.lock(2)
            assert a.locks[2] is not None and np.allclose(a.locks[2], b.locks[2], rtol=1e-12, atol=1e-12)
        w = 2 * np.pi * 0.5 * k * T
        ref = q0 + np.array([0.05 * np.sin(w), 0.05 * (1 - np.cos(w)), 0.0, 0.0, 0.0, 0.05 * np.sin(w)])
        wrench = G + kp * (ref - a.q) - kd * a.qd + rng.normal(0.0, [5.0, 5.0, 5.0, 0.5, 0.5, 0.5])
        res = solver.solve(a.geometry.structure_matrix(a.q), wrench)
        assert res.feasible, k
        tau_m = a.rp * res.tau * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, rig.n))
        if k % 97 == 0:
            tau_m[k % rig.n] = -0.1  # a slack cable now and then
        a.advance(tau_m, T)
        st.advance(b, tau_m, T)
        dq = max(dq, float(np.abs(a.q - b.q).max()))
        dqd = max(dqd, float(np.abs(a.qd - b.qd).max()))
        dtau = max(dtau, float(np.abs(a.tau - b.tau).max()))
        domega = max(domega, float(np.abs(a.omega - b.omega).max()))
        tmax = max(tmax, float(a.tau.max()))
        turned = max(turned, abs(float(a.q[5] - q0[5])))
    steps = n * int(round(T / a.dt))
    eps = np.finfo(float).eps
    assert steps == 2000 and a.t == b.t
    assert dq <= steps * eps * 1.0 and dqd <= steps * eps * 1.0, (dq, dqd)
    assert dtau <= steps * eps * 100.0 * tmax and domega <= steps * eps * 1.0 / a.rp, (dtau, domega)
    assert a.slack_events == b.slack_events > 0
    # the step's by-product: cable lengths at the state (the drives' position feedback)
    assert np.allclose(st.lengths, b.geometry.lengths(b.q), atol=1e-14, rtol=0)
    assert st.lengths_q == tuple(b.q.tolist())
    # the fixture's release test: ||J tau - G|| at rest with one cable slack (no push)
    tau_m = a.rp * solver.solve(b.geometry.structure_matrix(b.q), G).tau
    tau_m[4] = -0.2
    expect = np.linalg.norm(b.geometry.structure_matrix(b.q) @ np.maximum(tau_m / b.rp, 0.0) - G)
    assert abs(st.wrench_error(b, tau_m.tolist()) - expect) <= 1e-12 * max(1.0, expect)
    # the run moved and turned the platform (a robot at rest would prove little): centimetres, hundredths of rad
    assert np.linalg.norm(a.q[:2] - q0[:2]) > 0.01 and turned > 0.01
