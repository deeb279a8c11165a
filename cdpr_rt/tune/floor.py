"""Where the lowest cable tensions come from: one scenario of a rig (with optional overrides) on the offline
simulation, logged at every controller step, split into the desired tension and the inner loop's error.

With the static actuator of eq. 13 the true tension during step k is the desired tension tau_d(k) computed at
step k plus the inner-loop error (friction compensation error and the RISE integrals' response to the load-cell
noise); the log's true tension at step k+1 is the one that tau_m(k) produced, so the inner-loop error is
``tau[k+1] - tau_d[k]``. Printed: the RMS error of the window, the least true and desired tension, the samples
(cable and step) below t_min - margin, the inner-loop error's standard deviation per cable after the first
second and its least value, the energy and the largest true tension.

    python -m cdpr_rt.tune.floor config/tuned_planar4.toml --scenario noise --duration 30 \\
        --set '{"control": {"rise": {"ks": 2.0}}}'
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cdpr_rt.config import load_rig
from cdpr_rt.sim.offline import SCENARIOS, run_scenario
from cdpr_rt.tune.variants import merge, rig_with


def tension_floor(rig, scenario: str, duration: float, margin: float = 2.0) -> dict:
    """Figures of one run at a per-step log (see the module doc)."""
    dt = rig.control["period"]
    res = run_scenario(rig, scenario, duration, log_rate=1.0 / dt)
    m, log = res["metrics"], res["log"]
    t_min = rig.tension["t_min"]
    tau, tau_d = log["tau_meas"], log["tau_des"]
    e_in = tau[1:] - tau_d[:-1]
    skip = min(int(round(1.0 / dt)), max(0, len(e_in) - 2))
    return {
        "rms_e_window_mm": 1e3 * m["rms_e_window"] if m["rms_e_window"] is not None else None,
        "tau_min": m["tau_min"],
        "tau_des_min": m["tau_des_min"],
        "tau_max": m["tau_max"],
        "samples_below": int(np.count_nonzero(tau < t_min - margin)),
        "slack_events": m["slack_events"],
        "inner_error_sd": [float(x) for x in e_in[skip:].std(axis=0)],
        "inner_error_min": [float(x) for x in e_in.min(axis=0)],
        "energy": m["energy"],
        "infeasible_cycles": m["infeasible_cycles"],
        "saturated_cycles": m["saturated_cycles"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cdpr_rt.tune.floor", description=__doc__.split("\n")[0])
    ap.add_argument("rig")
    ap.add_argument("--scenario", default="noise", choices=SCENARIOS)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--plant-dt", type=float, default=1e-3, help="plant step, s (0: the rig's)")
    ap.add_argument("--margin", type=float, default=2.0, help="N below t_min counted")
    ap.add_argument("--set", default="{}", help="JSON of rig-file tables merged over the rig")
    a = ap.parse_args(argv)
    over = json.loads(a.set)
    if a.plant_dt > 0:
        over = merge({"simulation": {"plant_dt": a.plant_dt}}, over)
    rig = rig_with(load_rig(a.rig), over)
    f = tension_floor(rig, a.scenario, a.duration, a.margin)
    print(json.dumps(f, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
