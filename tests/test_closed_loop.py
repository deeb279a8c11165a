"""Closed-loop simulations: the paper's Simulations 1-4 on config/paper_planar4.toml (30 s each, run in
parallel once per test session) and a short nominal run of the spatial 8-cable rig.

The comparisons are asserted as the numbers we measured (docs/reproduction.md), not as the paper's words.
"""

from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from tests.conftest import CONFIG

pytestmark = pytest.mark.slow


def _run(args):
    from cdpr_rt.config import load_rig
    from cdpr_rt.sim.offline import run_scenario

    rig_file, name, duration = args
    res = run_scenario(load_rig(CONFIG / rig_file), name, duration)
    return name, res["metrics"], {k: res["log"][k] for k in ("t", "tau_meas", "e_norm", "e")}


@pytest.fixture(scope="module")
def paper_runs():
    names = ["nominal", "pid", "nonadaptive", "noise"]
    with ProcessPoolExecutor(max_workers=2) as ex:
        out = list(ex.map(_run, [("paper_planar4.toml", n, 30.0) for n in names]))
    return {name: (m, log) for name, m, log in out}


def test_sim1_nominal_keeps_every_cable_in_tension_and_the_error_bounded(paper_runs, planar_rig):
    m, log = paper_runs["nominal"]
    assert m["slack_events"] == 0
    assert m["tau_min"] > 2.0  # measured 3.0 N (t_min 5 N, minus inner-loop error)
    assert m["tau_max"] < planar_rig.tension["t_max"]
    assert m["infeasible_cycles"] == 0
    assert m["max_e"] < 0.25  # initial error norm 0.158, peak 0.212 at t ~ 1 s
    assert m["rms_e_10_30"] < 0.035  # measured 0.0239 m
    assert m["max_e_10_30"] < 0.05
    # the position part of the error (x, y), as the runtime reports it beside |e|: from the logged e, which
    # keeps a sample every few steps (hence 1 %; the metric sums every step)
    w = (log["t"] >= 10.0) & (log["t"] <= 30.0)
    rms_pos = np.sqrt(np.mean(np.sum(log["e"][w, :2] ** 2, axis=1)))
    assert m["rms_pos_10_30"] == pytest.approx(rms_pos, rel=0.01)
    assert m["rms_pos_10_30"] <= m["rms_e_10_30"]
    # the error leaves its initial value: the last 20 s are far below the start
    assert np.max(log["e_norm"][log["t"] >= 10]) < 0.3 * log["e_norm"][0]
    # the mass estimate moved from 0.9 m toward the true 8 kg; the inertia estimate, never excited
    # (phi_d = 0), leaks toward zero at sigma1 * Gamma_2 = 0.05 /s: 0.45 e^-1.5 = 0.100
    assert abs(m["theta_hat_final"][0] - 8.0) < 0.3
    assert m["theta_hat_final"][1] == pytest.approx(0.45 * np.exp(-0.05 * 30), rel=0.05)


def test_sim2_pid_inner_loop_is_close_to_rise_here(paper_runs):
    nom, pid = paper_runs["nominal"][0], paper_runs["pid"][0]
    ratio = pid["rms_e_10_30"] / nom["rms_e_10_30"]
    # measured 1.08: the paper's "significant improvement" over PID does not reproduce with the
    # lambda-tuned PID of cdpr_rt/control/inner.py on the static actuator of eq. 13
    assert 1.0 < ratio < 1.25
    assert pid["max_e_10_30"] > nom["max_e_10_30"]  # measured 0.042 against 0.034 m
    assert pid["slack_events"] == 0


def test_sim3_nonadaptive_feedforward_tracks_much_worse(paper_runs):
    nom, non = paper_runs["nominal"][0], paper_runs["nonadaptive"][0]
    assert non["rms_e_10_30"] > 4 * nom["rms_e_10_30"]  # measured 0.162 against 0.024 m
    assert non["theta_hat_final"] == pytest.approx([7.6, 0.285])  # fixed 5 % low, not adapted
    # the paper says the adaptive controller uses less energy; with theta_hat 5 % low the non-adaptive run
    # sags and pulls less: measured 3.0e5 against 4.3e5 N^2 s
    assert non["energy"] < nom["energy"]


def test_sim4_noise_degrades_tracking_and_slackens_cables(paper_runs):
    nom, noi = paper_runs["nominal"][0], paper_runs["noise"][0]
    r = noi["rms_e_10_30"] / nom["rms_e_10_30"]
    assert 2.0 < r < 5.0  # measured 2.7 (0.066 m)
    assert noi["max_e"] < 0.3  # still bounded
    assert noi["slack_events"] > 0  # measured: a cable went slack in 447 samples
    assert noi["delta_hat_final"] > nom["delta_hat_final"]  # noise keeps ||r|| up, delta_hat grows


def test_spatial8_nominal_tracks_with_cables_in_tension(spatial_rig):
    from cdpr_rt.sim.offline import run_scenario

    res = run_scenario(spatial_rig, "nominal", 8.0)
    m, log = res["metrics"], res["log"]
    assert m["slack_events"] == 0 and m["infeasible_cycles"] == 0
    assert m["tau_min"] > 0.5 * spatial_rig.tension["t_min"]
    assert m["max_e"] < 0.15  # measured 0.092 (initial error norm 0.087)
    assert log["e_norm"][-1] < 0.5 * log["e_norm"][0]


def test_closed_loop_with_qp_solver_matches_closed_form(planar_rig):
    """The bounded QP distributes tensions differently but the wrench is the same: tracking agrees."""
    from cdpr_rt.sim.offline import run_scenario

    a = run_scenario(planar_rig, "nominal", 6.0, solver="closed_form")["metrics"]
    b = run_scenario(planar_rig, "nominal", 6.0, solver="qp")["metrics"]
    assert b["slack_events"] == 0 and b["infeasible_cycles"] == 0
    assert b["max_e"] == pytest.approx(a["max_e"], rel=0.2)
    assert b["tau_max"] <= planar_rig.tension["t_max"]
