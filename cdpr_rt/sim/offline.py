"""Offline closed-loop simulation: the paper's Simulations 1-4 on a rig file.

The controller runs at its own period with zero-order hold on the motor torque; the plant (cdpr_rt.sim.plant)
integrates with its finer fixed step. Measurements seen by the controller: pose q and velocity qdot of the
end-effector, cable tensions (load cells) and shaft speeds omega, each ideal or with white noise.

Scenarios (paper Section 4):
  nominal      Sim 1: RISE inner loop, adaptive feedforward, ideal measurements.
  pid          Sim 2: as nominal, PID inner loop (tuning in cdpr_rt/control/inner.py).
  nonadaptive  Sim 3: theta_hat fixed at (1 - nonadaptive_offset) x nominal (5 % low), eq. 27 off;
               the robust term keeps its adaptation (29), as the paper changes only the feedforward.
  noise        Sim 4: white noise on pose, velocity and load cells with the paper's covariances
               (2e-3, 2e-4, 20), taken as per-sample variances at noise_ref_rate (1 kHz) and scaled with the
               controller rate so that the noise power spectral density stays the same.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.control.controller import Controller
from cdpr_rt.control.inner import gearbox_friction
from cdpr_rt.sim.plant import Plant
from cdpr_rt.sim.plots import make_scenario_figures

SCENARIOS = ("nominal", "pid", "nonadaptive", "noise")


@dataclass
class ScenarioSpec:
    name: str
    inner: str = "rise"
    adapt: bool = True
    theta_scale: float | None = None
    noise: bool = False


def scenario_spec(rig, name: str) -> ScenarioSpec:
    if name == "nominal":
        return ScenarioSpec(name, inner=rig.control["inner"])
    if name == "pid":
        return ScenarioSpec(name, inner="pid")
    if name == "nonadaptive":
        return ScenarioSpec(name, adapt=False, theta_scale=1.0 - rig.simulation["nonadaptive_offset"])
    if name == "noise":
        return ScenarioSpec(name, noise=True)
    raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)} or all")


def initial_motor_torque(rig, plant: Plant, ctrl: Controller) -> np.ndarray:
    """The pretension the arming sequence leaves: the motors hold the controller's first desired tensions at q0
    (so the inner loop starts converged, e_tau(0) ~ 0); the controller is reset afterwards."""
    T = rig.control["period"]
    ctrl.step(0.0, plant.q, plant.qd, np.zeros(rig.n), np.zeros(rig.n), T)
    tau_d0 = ctrl.tau_d.copy()
    ctrl.reset()
    return rig.actuator["pulley_radius"] * tau_d0 + gearbox_friction(np.zeros(rig.n), plant.fv, plant.fc, plant.fk)


def run_scenario(
    rig,
    name: str,
    duration: float | None = None,
    log_rate: float = 100.0,
    progress=None,
    solver: str | None = None,
    plant_t0: float = 0.0,
    window: tuple[float, float] | None = None,
    stop=None,
) -> dict:
    """One scenario; `plant_t0` starts the plant's clock (the disturbance phase) later than the trajectory's,
    as on the rig, where the arming sequence runs before the trajectory starts.

    ``window`` (t0, t1): the extra metrics ``*_window`` (mean error vector, rms error, mean filtered error r)
    are taken over it; default [10, 30] s clipped to the run. ``stop(t, e_norm)``: called every controller
    step; a true return ends the run early (``metrics["stopped_at"]``), e.g. a search dropping a candidate
    that has left the workspace. Neither changes the other metrics of a full run."""
    spec = scenario_spec(rig, name)
    sim = rig.simulation
    duration = float(duration or sim["duration"])
    T = rig.control["period"]
    theta0 = None
    if spec.theta_scale is not None:
        theta0 = rig.body.theta * spec.theta_scale
    ctrl = Controller(rig, inner=spec.inner, adapt=spec.adapt, theta_hat0=theta0, solver=solver)
    plant = Plant(rig)
    plant.t = float(plant_t0)
    plant.tau_m = initial_motor_torque(rig, plant, ctrl)
    plant.measure()
    rng = np.random.default_rng(sim["seed"])
    scale = (1.0 / T) / sim["noise_ref_rate"]
    sd_pose = math.sqrt(sim["noise_pose_var"] * scale) if spec.noise else 0.0
    sd_vel = math.sqrt(sim["noise_vel_var"] * scale) if spec.noise else 0.0
    sd_ten = math.sqrt(sim["noise_tension_var"] * scale) if spec.noise else 0.0

    steps = int(round(duration / T))
    dec = max(1, int(round(1.0 / (log_rate * T))))
    nlog = steps // dec + 1
    dof, n = rig.dof, rig.n
    log = {
        k: np.zeros((nlog, m))
        for k, m in (
            ("q", dof),
            ("q_des", dof),
            ("e", dof),
            ("tau_meas", n),
            ("tau_des", n),
            ("tau_m", n),
            ("theta_hat", ctrl.outer.n_params),
        )
    }
    log["t"] = np.zeros(nlog)
    log["delta_hat"] = np.zeros(nlog)
    e2_sum, e2_cnt, emax_win, emax = 0.0, 0, 0.0, 0.0
    npos, p2_sum = (2 if dof == 3 else 3), 0.0  # the position part of e: x, y (planar) or x, y, z
    tmin, tmax, energy = math.inf, -math.inf, 0.0
    infeasible = 0
    w0, w1 = window if window is not None else (10.0, 30.0)
    w1 = min(w1, duration)
    e_win = np.zeros(dof)
    r_win = np.zeros(dof)
    th_win = np.zeros(ctrl.outer.n_params)
    dh_win = 0.0
    ytr_win = np.zeros(ctrl.outer.n_params)
    th_w0 = th_w1 = None
    e2_win, n_win, emax_w = 0.0, 0, 0.0
    sat_cycles, tau_d_min, tau_d_max = 0, math.inf, -math.inf
    stopped_at = None
    oc = ctrl.outer
    th_band_lo = oc.theta_min + oc.band * (oc.theta_max - oc.theta_min)
    th_band_hi = oc.theta_max - oc.band * (oc.theta_max - oc.theta_min)
    dh_band = oc.band * oc.delta_max
    proj_theta = np.zeros(oc.n_params, dtype=int)  # cycles with theta_hat_j inside a projection band
    proj_delta = 0  # cycles with delta_hat inside a projection band
    wall0 = time.monotonic()
    last_print = wall0
    j = 0
    for k in range(steps + 1):
        t = k * T
        q_m, qd_m, tau_m_meas = plant.q, plant.qd, plant.tau
        if spec.noise:
            q_m = q_m + rng.normal(0.0, sd_pose, dof)
            qd_m = qd_m + rng.normal(0.0, sd_vel, dof)
            tau_m_meas = tau_m_meas + rng.normal(0.0, sd_ten, n)
        tau_m = ctrl.step(t, q_m, qd_m, tau_m_meas, plant.omega, T)
        if not ctrl.tension.feasible:
            infeasible += 1
        e = plant.q - ctrl.qd
        en = float(np.sqrt(e @ e))
        emax = max(emax, en)
        if 10.0 <= t <= 30.0:
            e2_sum += en * en
            e2_cnt += 1
            p2_sum += float(e[:npos] @ e[:npos])
            emax_win = max(emax_win, en)
        if w0 <= t <= w1:
            e_win += e
            r_win += ctrl.outer.r
            th_win += ctrl.outer.theta_hat
            dh_win += ctrl.outer.delta_hat
            ytr_win += ctrl.outer.r @ ctrl.outer.regressor(ctrl.qd, ctrl.qd_dot, ctrl.qd_ddot)
            if th_w0 is None:
                th_w0 = [float(x) for x in ctrl.outer.theta_hat]
            th_w1 = [float(x) for x in ctrl.outer.theta_hat]
            e2_win += en * en
            emax_w = max(emax_w, en)
            n_win += 1
        if ctrl.n_saturated:
            sat_cycles += 1
        proj_theta += (oc.theta_hat < th_band_lo) | (oc.theta_hat > th_band_hi)
        if oc.delta_hat < dh_band or oc.delta_hat > oc.delta_max - dh_band:
            proj_delta += 1
        tau_d_min = min(tau_d_min, float(ctrl.tau_d.min()))
        tau_d_max = max(tau_d_max, float(ctrl.tau_d.max()))
        tau_true = plant.tau
        tmin = min(tmin, float(tau_true.min()))
        tmax = max(tmax, float(tau_true.max()))
        if k % dec == 0 and j < nlog:
            log["t"][j] = t
            log["q"][j] = plant.q
            log["q_des"][j] = ctrl.qd
            log["e"][j] = e
            log["tau_meas"][j] = tau_true
            log["tau_des"][j] = ctrl.tau_d
            log["tau_m"][j] = tau_m
            log["theta_hat"][j] = ctrl.outer.theta_hat
            log["delta_hat"][j] = ctrl.outer.delta_hat
            j += 1
        if k == steps:
            break
        if stop is not None and stop(t, en):
            stopped_at = t
            break
        plant.advance(tau_m, T)
        energy += float(plant.tau @ plant.tau) * T
        if progress is not None and time.monotonic() - last_print > 5.0:
            last_print = time.monotonic()
            progress(name, t, duration, time.monotonic() - wall0)
    for key in list(log):
        log[key] = log[key][:j]
    log["e_norm"] = np.linalg.norm(log["e"], axis=1)
    metrics = {
        "rms_e_10_30": math.sqrt(e2_sum / e2_cnt) if e2_cnt else None,
        "rms_pos_10_30": math.sqrt(p2_sum / e2_cnt) if e2_cnt else None,
        "max_e_10_30": emax_win if e2_cnt else None,
        "max_e": emax,
        "tau_min": tmin,
        "tau_max": tmax,
        "energy": energy,
        "theta_hat_final": [float(x) for x in ctrl.outer.theta_hat],
        "delta_hat_final": float(ctrl.outer.delta_hat),
        "slack_events": int(plant.slack_events),
        "infeasible_cycles": infeasible,
        "duration": duration,
        "wall_s": time.monotonic() - wall0,
        "window": [w0, w1],
        "mean_e_window": [float(x) for x in e_win / n_win] if n_win else None,
        "mean_r_window": [float(x) for x in r_win / n_win] if n_win else None,
        "mean_theta_hat_window": [float(x) for x in th_win / n_win] if n_win else None,
        "mean_delta_hat_window": dh_win / n_win if n_win else None,
        "mean_Ytr_window": [float(x) for x in ytr_win / n_win] if n_win else None,  # mean Y_d^T r (eq. 27)
        "theta_hat_window": [th_w0, th_w1],  # theta_hat at the window's first and last step
        "rms_e_window": math.sqrt(e2_win / n_win) if n_win else None,
        "max_e_window": emax_w if n_win else None,
        "saturated_cycles": sat_cycles,
        "tau_des_min": tau_d_min,
        "tau_des_max": tau_d_max,
        "projection_band_cycles_theta": [int(x) for x in proj_theta],
        "projection_band_cycles_delta": proj_delta,
        "stopped_at": stopped_at,
    }
    return {"name": name, "metrics": metrics, "log": log}


def _progress_line(name, t, duration, wall):
    print(f"  [{name}] t = {t:5.1f} / {duration:.0f} s  ({wall:4.1f} s wall)", file=sys.stderr, flush=True)


def _run_one(args):
    rig_path, name, duration = args
    rig = load_rig(rig_path)
    return run_scenario(rig, name, duration, progress=_progress_line)


def simulate(rig_path, scenarios, out_dir, duration=None, jobs=None, figures=True) -> dict:
    rig = load_rig(rig_path)  # validate before forking
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = jobs or min(len(scenarios), os.cpu_count() or 1)
    print(
        f"simulate: rig {rig.name} ({rig.dof}-DOF, {rig.n} cables), scenarios {', '.join(scenarios)}, "
        f"{duration or rig.simulation['duration']:.0f} s each, {jobs} process(es)",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.monotonic()
    results = {}
    if jobs > 1 and len(scenarios) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            for res in ex.map(_run_one, [(str(rig_path), s, duration) for s in scenarios]):
                results[res["name"]] = res
                print(
                    f"  [{res['name']}] done: rms_e_10_30 = {res['metrics']['rms_e_10_30']:.4g} m",
                    file=sys.stderr,
                    flush=True,
                )
    else:
        for s in scenarios:
            res = run_scenario(rig, s, duration, progress=_progress_line)
            results[s] = res
            print(f"  [{s}] done: rms_e_10_30 = {res['metrics']['rms_e_10_30']:.4g} m", file=sys.stderr, flush=True)
    metrics = {"rig": rig.name, "scenarios": {k: v["metrics"] for k, v in results.items()}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    np.savez_compressed(out / "series.npz", **{f"{k}__{f}": a for k, v in results.items() for f, a in v["log"].items()})
    if figures:
        make_scenario_figures(rig, {k: v["log"] for k, v in results.items()}, out)
    print(f"simulate: wrote {out / 'metrics.json'} and figures in {time.monotonic() - t0:.1f} s", file=sys.stderr)
    return metrics
