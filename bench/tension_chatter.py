"""Tension chatter of the default rig in a HIL run (hub + simulated robot, non-ideal sensors), per qdot source.

For each run: the std of the cycle-to-cycle change of the measured and of the desired tensions in the loop's
decimated series (every 10th running cycle), per 10 s window; delta_hat at the end; rms error over 10-30 s; the
faults; the largest single tension step; in real time, the largest wake-up delay of the loop and the overrun cycles
per window (a machine stall shows there).

    python bench/tension_chatter.py [--mode lockstep|realtime] [--velocity vision encoders] [--duration 30]
                                    [--repeat 1] [--json]

docs/realtime.md ("Velocity from the winch encoders") has its figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.runtime.loop import Runtime  # noqa: E402
from sim_bus.rig import simulated_rig  # noqa: E402

RIG = ROOT / "config" / "sim_planar4.toml"


def run_once(mode: str, velocity: str, duration: float) -> dict:
    lock = mode == "lockstep"
    rig = load_rig(RIG)
    rig.raw.pop("telemetry", None)
    rig.raw.setdefault("vision", {})["velocity"] = velocity
    box = {}
    with simulated_rig(
        RIG, rig, make_runtime=Runtime, lockstep=lock, ideal=False, workdir=tempfile.mkdtemp(prefix="cdpr-chatter-")
    ) as (rt, sim):

        def main():
            try:
                sim.pin_controller()  # as `cdpr-rt run` pins its loop (this thread only)
                box["r"] = rt.run(duration)
            except BaseException as exc:  # noqa: BLE001 - reported below
                box["error"] = exc

        th = threading.Thread(target=main, daemon=True)
        th.start()
        th.join(duration * 20 + 120)
        if th.is_alive():
            rt.request_stop("bench: timeout")
            th.join(30)
    if "error" in box:
        raise box["error"]
    res = box["r"]
    s = rt.series
    t = np.asarray(s["t"])
    tm = np.asarray(s["tau_meas"])
    td = np.asarray(s["tau_des"])
    out = {
        "mode": mode,
        "velocity": velocity,
        "faults": [f["trigger"] for f in res["faults"]],
        "rms_e_10_30_mm": round(1e3 * res["rms_e_10_30"], 2) if res["rms_e_10_30"] is not None else None,
        "tau_min": res["tau_min"],
        "delta_hat_end": round(float(np.asarray(s["delta_hat"])[-1]), 3),
        "windows": {},
    }
    for a in range(0, int(duration), 10):
        m = (t >= a) & (t < a + 10)
        if m.sum() > 10:
            out["windows"][f"{a}-{a + 10}"] = {
                "meas_N": round(float(np.std(np.diff(tm[m], axis=0))), 2),
                "des_N": round(float(np.std(np.diff(td[m], axis=0))), 2),
            }
    if len(t) > 2:
        d = np.max(np.abs(np.diff(tm, axis=0)), axis=1)
        i = int(np.argmax(d))
        out["largest_step"] = {"t": round(float(t[i + 1]), 3), "N": round(float(d[i]), 1)}
    if not lock:
        # the run time of every executed cycle, from its wake-up delay: a cycle woken `late` after its deadline
        # skipped floor(late / T) periods (the loop never catches up), and the last one ran at t_end
        n = min(res["cycles"], rt.stats.capacity)
        late = rt.stats.late_us[:n].astype(float) * 1e-6
        k = np.arange(n) + np.cumsum(np.floor(late / rt.T))
        t_cyc = k * rt.T + late
        t_cyc += (res["t_end"] - res["run_t0"]) - t_cyc[-1]
        for name, w in out["windows"].items():
            a, b = (float(x) for x in name.split("-"))
            m = (t_cyc >= a) & (t_cyc < b)
            w["max_wake_late_ms"] = round(float(np.max(late[m])) * 1e3, 1) if m.any() else None
            w["overrun_cycles"] = int(np.sum(late[m] > rt.T))
    out["_rt"] = rt  # for scripts that want the series; main() drops it
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime")
    ap.add_argument("--velocity", nargs="+", choices=("vision", "encoders"), default=["vision", "encoders"])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.duration <= 0 or args.repeat < 1:
        ap.error("--duration must be > 0 and --repeat >= 1")
    os.environ.setdefault("CDPR_STANDIN_SCHED", "fifo")
    results = []
    for r in range(args.repeat):
        for v in args.velocity:
            print(
                f"[{r + 1}/{args.repeat}] {args.mode} run, qdot from {v}, {args.duration:.0f} s ...",
                file=sys.stderr,
                flush=True,
            )
            res = run_once(args.mode, v, args.duration)
            res.pop("_rt", None)
            results.append(res)
            if args.json:
                print(json.dumps(res), flush=True)
            else:
                w = "  ".join(
                    f"{k} s: {x['meas_N']:5.2f} N"
                    + (
                        f" (late max {x['max_wake_late_ms']} ms, {x['overrun_cycles']} overruns)"
                        if "max_wake_late_ms" in x
                        else ""
                    )
                    for k, x in res["windows"].items()
                )
                ls = res.get("largest_step", {})
                print(
                    f"{args.mode:8s} {v:8s}  chatter (measured) {w}  delta_hat {res['delta_hat_end']:.2f}  "
                    f"rms e {res['rms_e_10_30_mm']} mm  faults {res['faults'] or 'none'}  largest step "
                    f"{ls.get('N')} N at {ls.get('t')} s",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
