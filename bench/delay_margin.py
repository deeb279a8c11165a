"""How much feedback delay the closed loop tolerates: the offline simulation of a rig (plant + controller, no I/O)
with the controller's measurements held back by d control periods.

    python bench/delay_margin.py [--rig config/sim_planar4.toml] [--duration 12] [--delays 0,2,3,4,5,6,8]
                                 [--jobs 2] [--json]

Each row delays one group of measurements by d periods (pose and velocity q, qdot; cable tensions; winch speeds
omega; or all of them, which is what a stand-in or a rig that lags behind by d periods gives) and reports the
smallest true cable tension after the first second, the plant's slack events (a cable at zero tension) and the
rms tracking error over the run. A simulated robot that lags behind the controller by several periods (a slow
machine) can go slack; the figures here are from the model only, so they say what the controller tolerates,
separate from any machine.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.control.controller import Controller  # noqa: E402
from cdpr_rt.sim.offline import initial_motor_torque  # noqa: E402
from cdpr_rt.sim.plant import Plant  # noqa: E402

GROUPS = {
    "pose": ("q",),
    "tension": ("tau",),
    "omega": ("omega",),
    "pose+tension": ("q", "tau"),
    "all": ("q", "tau", "omega"),
}


def run_one(rig_path: str, duration: float, group: str, d: int) -> dict:
    rig = load_rig(rig_path)
    T = float(rig.control["period"])
    ctrl = Controller(rig)
    plant = Plant(rig)
    plant.tau_m = initial_motor_torque(rig, plant, ctrl)
    plant.measure()
    delayed = GROUPS[group]
    snap = (plant.q.copy(), plant.qd.copy(), plant.tau.copy(), plant.omega.copy())
    hist = collections.deque([snap] * (d + 1), maxlen=d + 1)
    tmin, e2, ne = math.inf, 0.0, 0
    steps = int(round(duration / T))
    finite = True
    for k in range(steps):
        t = k * T
        hist.append((plant.q.copy(), plant.qd.copy(), plant.tau.copy(), plant.omega.copy()))
        old = hist[0]
        q, qd = (old[0], old[1]) if "q" in delayed else (plant.q, plant.qd)
        tau = old[2] if "tau" in delayed else plant.tau
        om = old[3] if "omega" in delayed else plant.omega
        tau_m = ctrl.step(t, q, qd, tau, om, T)
        plant.advance(tau_m, T)
        if not np.all(np.isfinite(plant.q)):
            finite = False
            break
        if t >= 1.0:
            tmin = min(tmin, float(plant.tau.min()))
        e = plant.q - ctrl.qd
        e2 += float(e @ e)
        ne += 1
    return {
        "group": group,
        "delay_periods": d,
        "delay_ms": d * T * 1e3,
        "tau_min": tmin if finite else None,
        "slack_events": int(plant.slack_events),
        "rms_e_mm": 1e3 * math.sqrt(e2 / max(ne, 1)),
        "diverged": not finite,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rig", default=os.path.join(ROOT, "config", "sim_planar4.toml"))
    p.add_argument("--duration", type=float, default=12.0, help="seconds of trajectory per run (default 12)")
    p.add_argument("--delays", default="0,2,3,4,5,6,8", help="comma-separated delays in control periods")
    p.add_argument("--groups", default=",".join(GROUPS), help=f"comma-separated, of {', '.join(GROUPS)}")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--json", action="store_true", help="end with one JSON line of every row")
    a = p.parse_args(argv)
    try:
        delays = [int(x) for x in a.delays.split(",") if x.strip()]
        if not delays or min(delays) < 0:
            raise ValueError
    except ValueError:
        p.error(f"--delays must be non-negative integers separated by commas, got {a.delays!r}")
    groups = [g.strip() for g in a.groups.split(",") if g.strip()]
    bad = [g for g in groups if g not in GROUPS]
    if bad:
        p.error(f"unknown group(s) {bad}; known: {', '.join(GROUPS)}")
    if a.duration <= 1.0:
        p.error("--duration must be more than 1 s (the first second is not scored)")
    jobs = [(g, d) for g in groups for d in delays]
    print(
        f"delay margin of {os.path.relpath(a.rig, ROOT)}: {len(jobs)} offline runs of {a.duration:g} s "
        f"on {a.jobs} process(es)",
        flush=True,
    )
    t0 = time.monotonic()
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        futs = [ex.submit(run_one, a.rig, a.duration, g, d) for g, d in jobs]
        for i, f in enumerate(futs):
            rows.append(f.result())
            print(
                f"  [{i + 1}/{len(jobs)}] {rows[-1]['group']:>12} delayed {rows[-1]['delay_ms']:4.1f} ms done "
                f"({time.monotonic() - t0:.0f} s)",
                flush=True,
            )
    print(f"\n{'delayed':>12} | " + " | ".join(f"{d:>2} periods" for d in delays))
    for g in groups:
        cells = []
        for d in delays:
            r = next(r for r in rows if r["group"] == g and r["delay_periods"] == d)
            if r["diverged"]:
                cells.append("  diverged")
            elif r["slack_events"]:
                cells.append(f"SLACK {r['slack_events']}")
            else:
                cells.append(f"{r['tau_min']:6.1f} N  ")
        print(f"{g:>12} | " + " | ".join(c.rjust(10) for c in cells))
    print("(cells: smallest true tension after 1 s, or SLACK and the plant's slack events)")
    if a.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
