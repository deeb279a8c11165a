"""The tracking error of the paper gains taken apart: leakage bias of eq. 27, disturbance, noise.

In this code eq. 27 is theta_hat_dot = Proj(-Gamma (Y_d^T r + sigma1 theta_hat)) (cdpr_rt/control/outer.py).
Integrated over a window [t0, t1] of length T_w, with the projection inactive:

    mean(Y_d^T r) = -sigma1 mean(theta_hat) - (theta_hat(t1) - theta_hat(t0)) / (Gamma T_w)

For the planar robot Y_d = [[xdd_d, 0], [g + ydd_d, 0], [0, phidd_d]] (eq. 91), so the mass row reads
xdd_d r_x + (g + ydd_d) r_y; on the circle of eq. 92 |qdd_d| = 0.011 m/s^2 << g, so mean(r_y) = -sigma1 m_hat / g.
With r = edot + alpha1 Tanh(e) (17), mean(edot) = (e(t1) - e(t0)) / T_w, hence the steady bias

    mean e_y = -sigma1 m_hat / (g alpha1)        (tanh(e) = e at these sizes)

The leakage fixes only e_y: the inertia row has phidd_d = 0 (phi_d = 0), so it constrains nothing and the
inertia estimate simply decays; nothing in eq. 27 fixes e_x or e_phi. The PD gains do not enter the bias: they
set where m_hat settles (the feedback supplies the weight that m_hat g lacks), not the mean of r.

``python -m cdpr_rt.tune.bias --rig config/paper_planar4.toml`` runs the cases below one after another and
prints the table (markdown); ``--json FILE`` keeps the metrics, ``--from-json FILE`` prints without running.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from cdpr_rt.config import load_rig
from cdpr_rt.sim.offline import run_scenario
from cdpr_rt.tune.variants import merge, no_disturbance, no_leakage, noise_only, rig_with

# name -> (scenario, override builder(dof)), in the order printed
CASES = {
    "nominal": ("nominal", lambda dof: {}),
    "nominal, no disturbance": ("nominal", no_disturbance),
    "nominal, sigma1 = 0": ("nominal", lambda dof: no_leakage()),
    "nominal, sigma1 = 0, no disturbance": ("nominal", lambda dof: merge(no_leakage(), no_disturbance(dof))),
    "noise": ("noise", lambda dof: {}),
    "noise, no disturbance": ("noise", no_disturbance),
    "noise: pose only, no disturbance": ("noise", lambda dof: merge(noise_only("pose"), no_disturbance(dof))),
    "noise: velocity only, no disturbance": ("noise", lambda dof: merge(noise_only("vel"), no_disturbance(dof))),
    "noise: load cells only, no disturbance": ("noise", lambda dof: merge(noise_only("tension"), no_disturbance(dof))),
}
DEFAULT_CASES = ("nominal", "nominal, no disturbance", "nominal, sigma1 = 0", "noise", "noise, no disturbance")


def leakage_prediction(rig, metrics: dict) -> dict:
    """The bias eq. 27 predicts from a run's window metrics (planar robot): e_y exactly from the window
    identity above, and the plain steady formula -sigma1 m_hat / (g alpha1)."""
    oc = rig.control["outer"]
    s1, a1, g = oc["sigma1"], oc["alpha1"], rig.body.gravity
    th0, th1 = metrics["theta_hat_window"]
    w0, w1 = metrics["window"]
    tw = w1 - w0
    m_mean = metrics["mean_theta_hat_window"][0]
    gam = oc["gamma_theta"][0]
    drift = (th1[0] - th0[0]) / (gam * tw) if gam > 0 else 0.0
    ytr_pred = -s1 * m_mean - drift  # mean Y_d^T r, mass row
    steady = -s1 * m_mean / (g * a1)
    return {
        "steady_e_y": steady,
        "ytr_pred": ytr_pred,
        "ytr_meas": metrics["mean_Ytr_window"][0],
        "r_y_pred": ytr_pred / g,
        "r_y_meas": metrics["mean_r_window"][1],
        "drift_term": drift,
    }


def run_cases(rig, names=DEFAULT_CASES, duration=None, progress=None) -> dict:
    out = {}
    for name in names:
        scen, over = CASES[name]
        variant = rig_with(rig, over(rig.dof))
        if progress:
            progress(f"bias: running {name!r} ({scen})")
        res = run_scenario(variant, scen, duration)
        m = res["metrics"]
        m["prediction"] = leakage_prediction(variant, m)
        m["scenario"] = scen
        out[name] = m
    return out


def _rms_about_mean(m: dict) -> float:
    """RMS of e about its window mean: sqrt(rms^2 - |mean|^2)."""
    mu = m["mean_e_window"]
    return math.sqrt(max(0.0, m["rms_e_window"] ** 2 - sum(x * x for x in mu)))


def format_table(rows: dict) -> str:
    lines = [
        "| case | mean e_x (mm) | mean e_y (mm) | mean e_phi (mrad) | leakage e_y (mm) | rms e (mm) | "
        "|mean e| (mm) | rms about mean (mm) | m_hat mean (kg) | delta_hat mean |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows.items():
        ex, ey, ep = m["mean_e_window"]
        p = m["prediction"]
        mu = math.sqrt(ex * ex + ey * ey + ep * ep)
        lines.append(
            f"| {name} | {1e3 * ex:.2f} | {1e3 * ey:.2f} | {1e3 * ep:.2f} | {1e3 * p['steady_e_y']:.2f} | "
            f"{1e3 * m['rms_e_window']:.2f} | {1e3 * mu:.2f} | {1e3 * _rms_about_mean(m):.2f} | "
            f"{m['mean_theta_hat_window'][0]:.3f} | {m['mean_delta_hat_window']:.2f} |"
        )
    return "\n".join(lines)


def format_balance(rows: dict) -> str:
    """The window identity of eq. 27, measured against predicted (mass row)."""
    lines = [
        "| case | mean Y_d^T r measured | -sigma1 mean m_hat - drift | mean r_y (mm/s) | drift term |",
        "|---|---|---|---|---|",
    ]
    for name, m in rows.items():
        p = m["prediction"]
        lines.append(
            f"| {name} | {p['ytr_meas']:.5f} | {p['ytr_pred']:.5f} | {1e3 * p['r_y_meas']:.3f} | "
            f"{p['drift_term']:.5f} |"
        )
    return "\n".join(lines)


def format_clamps(rows: dict) -> str:
    lines = [
        "| case | rms e (mm) | tau min (N) | tau max (N) | tau_d max (N) | slack samples | infeasible cycles | "
        "saturated cycles | theta_hat in proj. band (cycles) | delta_hat in proj. band (cycles) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows.items():
        lines.append(
            f"| {name} | {1e3 * m['rms_e_10_30']:.1f} | {m['tau_min']:.1f} | {m['tau_max']:.1f} | "
            f"{m['tau_des_max']:.1f} | {m['slack_events']} | {m['infeasible_cycles']} | "
            f"{m['saturated_cycles']} | {m['projection_band_cycles_theta']} | "
            f"{m['projection_band_cycles_delta']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdpr_rt.tune.bias", description=__doc__.split("\n")[0])
    ap.add_argument("--rig", default="config/paper_planar4.toml")
    ap.add_argument(
        "--cases",
        default=";".join(DEFAULT_CASES),
        help=f"separated by ';' (the names hold commas), or 'all'; from: {'; '.join(CASES)}",
    )
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--json", help="write the metrics here")
    ap.add_argument("--from-json", help="print the tables of an earlier --json run")
    a = ap.parse_args(argv)
    rig = load_rig(a.rig)
    if a.from_json:
        rows = json.loads(Path(a.from_json).read_text())
    else:
        names = list(CASES) if a.cases == "all" else [c.strip() for c in a.cases.split(";") if c.strip()]
        unknown = [n for n in names if n not in CASES]
        if unknown:
            ap.error(f"unknown case(s) {unknown}")
        rows = {}
        for n in names:  # one at a time, saved as it goes
            rows.update(run_cases(rig, [n], a.duration, lambda s: print(s, file=sys.stderr, flush=True)))
            if a.json:
                Path(a.json).write_text(json.dumps(rows, indent=2))
    print(format_table(rows))
    print()
    print(format_balance(rows))
    print()
    print(format_clamps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
