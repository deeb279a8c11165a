"""The gain search on the offline simulation (cdpr_rt.tune): short horizons, fixed seeds, no lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cdpr_rt.config import load_rig, read_rig_layers
from cdpr_rt.sim.offline import run_scenario
from cdpr_rt.tune.bias import leakage_prediction
from cdpr_rt.tune.closure import closure_along, null_vector
from cdpr_rt.tune.floor import tension_floor
from cdpr_rt.tune.search import (
    Constraints,
    Horizon,
    check,
    from_vector,
    gains_of,
    gains_overrides,
    rig_file_text,
    to_vector,
    tune,
)
from cdpr_rt.tune.variants import rig_with

CONFIG = Path(__file__).resolve().parent.parent / "config"
PAPER = CONFIG / "paper_planar4.toml"


@pytest.fixture(scope="module")
def rig():
    return load_rig(PAPER)


@pytest.fixture(scope="module")
def short_search(rig):
    hz = Horizon(duration=1.0, window=(0.5, 1.0), plant_dt=1e-3, scenarios=("nominal",), seeds=(1,))
    # the window lies in the start transient (error ~0.2 m), so the error bound is opened up
    cons = Constraints(t_margin=2.0, energy_factor=1.5, max_error=1.0)
    return tune(rig, budget=4, horizon=hz, constraints=cons), hz, cons


def test_search_beats_the_start_and_meets_the_constraints(rig, short_search):
    res, hz, cons = short_search
    assert res.start.feasible
    assert res.best.feasible
    assert res.best.objective < 0.9 * res.start.objective  # at least 10 % better on the window
    assert len(res.history) <= 1 + 4  # the budget holds
    # re-run the best gains independently and check every constraint on the numbers themselves
    best = rig_with(
        rig, gains_overrides({k: np.asarray(v) if isinstance(v, list) else v for k, v in res.best.gains.items()})
    )
    m = run_scenario(
        rig_with(best, {"simulation": {"plant_dt": hz.plant_dt}}), "nominal", hz.duration, window=hz.window
    )["metrics"]
    assert m["rms_e_window"] == pytest.approx(res.best.objective, rel=1e-12)
    assert m["tau_min"] >= rig.tension["t_min"] - cons.t_margin
    assert m["tau_max"] <= rig.tension["t_max"] - cons.t_margin
    assert m["saturated_cycles"] == 0 and m["infeasible_cycles"] == 0
    assert m["energy"] <= cons.energy_factor * res.start.runs["nominal"]["energy"]
    assert check(rig, {"nominal": m}, cons, {"nominal": res.start.runs["nominal"]["energy"]}) == {}


def test_constraint_violations_are_reported(rig):
    m = run_scenario(rig_with(rig, {"simulation": {"plant_dt": 1e-3}}), "nominal", 0.5, window=(0.2, 0.5))["metrics"]
    # a negative margin puts the lower bound above every tension: a violation, and a positive one
    assert m["tau_min"] < rig.tension["t_min"] + 100.0
    v = check(rig, {"nominal": m}, Constraints(t_margin=-100.0, max_error=10.0), None)
    assert any("below t_min" in k for k in v) and all(x > 0 for x in v.values())
    v = check(rig, {"nominal": m}, Constraints(energy_factor=0.5, max_error=10.0), {"nominal": m["energy"]})
    assert list(v) == ["nominal: energy above factor"] and v["nominal: energy above factor"] == pytest.approx(1.0)


def test_log_gain_vector_round_trips_and_keeps_the_rotation_ratio(rig):
    g = gains_of(rig)
    x = to_vector(g, g)
    back = from_vector(x, g)
    for k in g:
        assert np.allclose(back[k], g[k])
    twice = from_vector(x + np.log(2.0) * np.eye(len(x))[0], g)
    assert np.allclose(twice["kp"], 2.0 * g["kp"])  # all three axes scale together


def test_written_rig_file_loads_and_extends_the_input(rig, tmp_path):
    g = gains_of(rig)
    g["kp"] = g["kp"] * 4.0
    g["sigma1"] = 0.001
    g["ks"] = 3.0
    out = tmp_path / "sub" / "tuned.toml"
    out.parent.mkdir()
    out.write_text(rig_file_text(PAPER, out, "paper_planar4_tuned", g, "test file\nsecond line"))
    tuned = load_rig(out)
    layers = read_rig_layers(out)
    assert len(layers) == 2 and Path(layers[0][0]).resolve() == PAPER.resolve()
    assert tuned.name == "paper_planar4_tuned"
    assert np.allclose(tuned.control["outer"]["kp"], 4.0 * rig.control["outer"]["kp"])
    assert tuned.control["outer"]["sigma1"] == 0.001 and tuned.control["rise"]["ks"] == 3.0
    # everything else comes from the input
    assert np.array_equal(tuned.geometry.A, rig.geometry.A)
    assert tuned.tension == rig.tension and tuned.control["outer"]["gamma_theta"].tolist() == [0.5, 5.0]


def test_leakage_prediction_matches_the_window_identity(rig):
    """Eq. 27 integrated over the window: mean Y_d^T r = -sigma1 mean(m_hat) - drift, to rounding."""
    m = run_scenario(rig_with(rig, {"simulation": {"plant_dt": 1e-3}}), "nominal", 3.0, window=(1.0, 3.0))["metrics"]
    p = leakage_prediction(rig, m)
    # exact for the Euler step but for the one-sample offset of the window ends (the mean has one term more
    # than the estimate's change), which in this transient window is 0.3 %; the leakage term is 17 % of it
    assert p["ytr_meas"] == pytest.approx(p["ytr_pred"], rel=5e-3)
    assert abs(p["ytr_meas"] - (p["ytr_pred"] + 0.01 * m["mean_theta_hat_window"][0])) > 0.05 * abs(p["ytr_pred"])
    assert p["steady_e_y"] == pytest.approx(-0.01 * m["mean_theta_hat_window"][0] / (9.81 * 0.4))


def test_closure_margin_of_the_paper_layout(rig):
    c = closure_along(rig, 24)
    assert c["min_null_component"] == pytest.approx(c["min_lp_margin"], abs=1e-6)
    assert 0.15 < c["min_null_component"] < 0.25
    # quasi-static tensions: the smallest at t_min, the largest below t_max
    assert c["static_tau_min"] == pytest.approx(rig.tension["t_min"])
    assert rig.tension["t_min"] < c["static_tau_max"] < rig.tension["t_max"]
    J = rig.geometry.structure_matrix(np.asarray(rig.trajectory["q0"]))
    n = null_vector(J)
    assert np.allclose(J @ n, 0.0, atol=1e-12) and n.sum() == pytest.approx(1.0)


def test_fixed_settings_reach_every_candidate_and_the_written_file(rig, tmp_path):
    """``fixed``: the QP solver with a lower t_max (mid-tension reference (t_min + t_max) / 2) runs in every
    candidate, not in the input's reference run, and the written file carries it."""
    hz = Horizon(duration=0.5, window=(0.2, 0.5), plant_dt=1e-3, scenarios=("nominal",), seeds=(1,))
    cons = Constraints(max_error=1.0, energy_factor=100.0)
    fixed = {"tension": {"solver": "qp", "t_max": 150.0}}
    res = tune(rig, budget=1, horizon=hz, constraints=cons, fixed=fixed)
    base, cands = res.history[0], res.history[1:]
    assert len(cands) == 2  # the start with the fixed settings, then one simplex vertex
    # the closed form puts the least tension at t_min; the QP pulls every cable towards 77.5 N
    assert base.runs["nominal"]["tau_des_min"] == pytest.approx(rig.tension["t_min"], abs=1e-6)
    for ev in cands:
        assert ev.runs["nominal"]["tau_des_min"] > rig.tension["t_min"] + 5.0
        assert ev.runs["nominal"]["tau_des_max"] <= 150.0 + 1e-6
    assert res.best is not base
    out = tmp_path / "tuned.toml"
    g = {k: np.asarray(v) if isinstance(v, list) else v for k, v in res.best.gains.items()}
    out.write_text(rig_file_text(PAPER, out, "t", g, "note", fixed))
    tuned = load_rig(out)
    assert tuned.tension["solver"] == "qp" and tuned.tension["t_max"] == 150.0
    assert tuned.tension["t_min"] == rig.tension["t_min"]
    assert np.allclose(tuned.control["outer"]["kp"], g["kp"]) and tuned.control["rise"]["ks"] == pytest.approx(g["ks"])
    m = run_scenario(rig_with(tuned, {"simulation": {"plant_dt": 1e-3}}), "nominal", 0.5, window=(0.2, 0.5))["metrics"]
    assert m["rms_e_window"] == pytest.approx(res.best.objective, rel=1e-9)


def test_tension_floor_splits_desired_tension_and_inner_loop_error(rig):
    """The true tension during step k is tau_d(k) plus the inner-loop error; with ideal measurements the
    RISE loop starts converged (e_tau(0) ~ 0), so the error stays well below the tensions themselves."""
    r = rig_with(rig, {"simulation": {"plant_dt": 1e-3}})
    f = tension_floor(r, "nominal", 0.5, margin=2.0)
    lo = rig.tension["t_min"] - 2.0
    assert (f["samples_below"] == 0) == (f["tau_min"] >= lo)
    assert f["tau_des_min"] == pytest.approx(rig.tension["t_min"], abs=1e-6)  # eq. 25: the least at t_min
    assert max(abs(x) for x in f["inner_error_min"]) < 3.0
    every = tension_floor(r, "nominal", 0.5, margin=-1000.0)  # the threshold above every tension
    assert every["samples_below"] == rig.n * (int(round(0.5 / rig.control["period"])) + 1)


def test_tune_confirms_its_best_candidates_in_lockstep_on_the_simulated_rig(tmp_path):
    """`cdpr-rt tune --confirm-rig`: the best candidates of the offline search run on the simulated rig in
    lockstep (simulated robot, drives, load cells, estimator), and the written file takes the best confirmed."""
    out, target = tmp_path / "out", tmp_path / "tuned.toml"
    cmd = [sys.executable, "-m", "cdpr_rt.cli", "tune", "--rig", str(PAPER), "--scenario", "nominal"]
    cmd += ["--budget", "0", "--duration", "1", "--window", "0.5,1", "--max-error", "1.0", "--final-duration", "0"]
    cmd += ["--no-figures", "--out", str(out), "--write", str(target)]
    # the main job's own tension criterion, t_min - 5 N (Table 1's gains dip to 6.6 N on the 10 N rig)
    cmd += ["--confirm-rig", str(CONFIG / "sim_planar4.toml"), "--confirm-duration", "1", "--t-margin", "5"]
    proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "tune: confirm 1/" in proc.stderr and "tune: confirmed candidate" in proc.stderr
    confirmed = json.loads((out / "confirm.json").read_text())
    assert confirmed
    t_min = load_rig(CONFIG / "sim_planar4.toml").tension["t_min"]
    for c in confirmed:
        # a real closed-loop run: no fault, cables in tension, an error of the start transient's size
        assert c["error"] is None and c["faults"] == []
        assert c["ok"] == (c["tau_min"] >= t_min - 5.0)
        assert 0.0 < c["rms"] < 0.3 and c["tau_min"] > 0.0
    tuned = load_rig(target)
    ok = [c for c in confirmed if c["ok"]]
    best = min(ok, key=lambda c: c["rms"])
    assert np.allclose(tuned.control["outer"]["kp"], best["gains"]["kp"])
    assert tuned.control["outer"]["sigma1"] == pytest.approx(best["gains"]["sigma1"])
