"""The 1 kHz loop against the simulated robot in real time (hub, simulated robot and controller as three
processes on this machine): deadline misses, wake-up lateness, cycle compute time, sensor-to-command latency
(load-cell frame received -> torque frames sent), measured bus load per bus. Runs once with the default
scheduler and once with SCHED_FIFO where the machine allows it (root with RLIMIT_RTPRIO), and optionally with
telemetry on and off in the same run.

    python bench/loop.py [--duration 60] [--json] [--no-fifo] [--telemetry-compare]

With --json the last line is {"deadline_miss_ratio", "wake_late_p99_us", "cycle_p99_us", "sensor_to_cmd_p99_us",
"bus_load"} for the default scheduling; the line before it ("details: {...}") has medians, maxima, faults and the
"fifo" / "telemetry" runs.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def run_once(rig_path: str, duration: float, fifo: bool, telemetry: bool) -> dict:
    from cdpr_rt.config import load_rig
    from cdpr_rt.runtime.loop import Runtime
    from cdpr_rt.runtime.runner import SimRig, _start_telemetry

    rig = load_rig(rig_path)
    if not telemetry:
        rig.raw.pop("telemetry", None)
    sim = SimRig(rig_path, rig, lockstep=False).start_hub()
    tele = None
    old = None
    try:
        rt = Runtime(rig, bus_overrides=sim.bus_overrides(), log=lambda m: print(f"  {m}", file=sys.stderr))
        rt.configure()
        sim.start_robot(rt.vision_port)
        sim.wait_ready()
        sim.pin_controller()
        if telemetry:
            args = argparse.Namespace(telemetry_port=free_port())
            tele = _start_telemetry(rig, rt, args)
        if fifo:
            old = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        res = rt.run(duration)
    finally:
        if old is not None:
            os.sched_setscheduler(0, old[0], old[1])
        if tele is not None:
            tele.stop()
        loads = sim.bus_load()
        sim.stop()
    s = res["stats"]
    return {"deadline_miss_ratio": res["deadline_miss_ratio"], "wake_late_p99_us": s.get("wake_late_p99_us"),
            "cycle_p99_us": s.get("cycle_p99_us"), "sensor_to_cmd_p99_us": s.get("sensor_to_cmd_p99_us"),
            "bus_load": loads, "cycle_median_us": s.get("cycle_median_us"),
            "wake_late_median_us": s.get("wake_late_median_us"), "wake_late_max_us": s.get("wake_late_max_us"),
            "cycle_max_us": s.get("cycle_max_us"), "sensor_to_cmd_median_us": s.get("sensor_to_cmd_median_us"),
            "cycles": res["cycles"], "faults": res["faults"], "rms_e_10_30": res["rms_e_10_30"]}


def fifo_allowed() -> tuple[bool, str]:
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        os.sched_setscheduler(0, old[0], old[1])
        return True, ""
    except (PermissionError, OSError) as exc:
        return False, str(exc)


def show(name, r):
    print(f"{name:22s} misses {r['deadline_miss_ratio'] * 100:7.3f} %  wake-late median/p99/max "
          f"{r['wake_late_median_us']}/{r['wake_late_p99_us']}/{r['wake_late_max_us']} us  cycle median/p99/max "
          f"{r['cycle_median_us']}/{r['cycle_p99_us']}/{r['cycle_max_us']} us  sensor->cmd median/p99 "
          f"{r['sensor_to_cmd_median_us']}/{r['sensor_to_cmd_p99_us']} us  bus load "
          + ", ".join(f"{k} {v * 100:.1f} %" for k, v in r["bus_load"].items() if v is not None)
          + (f"  FAULTS {r['faults']}" if r["faults"] else ""), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(ROOT / "config" / "sim_planar4.toml"))
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-fifo", action="store_true")
    ap.add_argument("--telemetry-compare", action="store_true",
                    help="also run with telemetry on, to compare cycle p99 with it off")
    args = ap.parse_args(argv)
    if args.duration <= 0:
        ap.error("--duration must be > 0")
    out = run_once(args.rig, args.duration, fifo=False, telemetry=False)
    show("default scheduler", out)
    if not args.no_fifo:
        ok, why = fifo_allowed()
        if ok:
            out["fifo"] = run_once(args.rig, args.duration, fifo=True, telemetry=False)
            show("SCHED_FIFO 50", out["fifo"])
        else:
            print(f"SCHED_FIFO not allowed here: {why}")
    if args.telemetry_compare:
        out["telemetry"] = run_once(args.rig, args.duration, fifo=False, telemetry=True)
        show("telemetry on", out["telemetry"])
        ratio = out["telemetry"]["cycle_p99_us"] / out["cycle_p99_us"]
        out["telemetry"]["cycle_p99_ratio_on_off"] = round(ratio, 3)
        print(f"cycle p99 telemetry on / off: {ratio:.3f}")
    print("targets: deadline misses <= 0.1 %, cycle p99 <= 200 us, sensor-to-command p99 <= 300 us, "
          "every bus <= 70 %")
    if args.json:
        print("details:", json.dumps(out))
        keys = ("deadline_miss_ratio", "wake_late_p99_us", "cycle_p99_us", "sensor_to_cmd_p99_us", "bus_load")
        print(json.dumps({k: out[k] for k in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
