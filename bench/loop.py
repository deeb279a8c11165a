"""The 1 kHz loop against the simulated robot in real time (hub, simulated robot and controller as three
processes on this machine): deadline misses, wake-up lateness, cycle compute time, sensor-to-command latency
(load-cell frame received -> torque frames sent), measured bus load per bus. Runs once with the default
scheduler and once with SCHED_FIFO where the machine allows it (root with RLIMIT_RTPRIO), and optionally with
telemetry on and off in the same run.

    python bench/loop.py [--rig RIG] [--duration 60] [--json] [--no-fifo] [--telemetry-compare]
                         [--standin-sched nice|fifo] [--compare-rig RIG2] [--repeat N]

First it measures the machine floor (a null 1 kHz loop and a fixed workload on the controller's core), so that
the loop's figures can be read against what this machine gives any Python loop in the same run.

``--compare-rig RIG2`` runs a second rig right after the first, in the same sitting (the default scheduler
only), and prints the ratio of the two cycle compute p99s, RIG / RIG2: the spatial rig against the planar one,

    python bench/loop.py --rig config/sim_spatial8.toml --compare-rig config/sim_planar4.toml --no-fifo --json

``--repeat N`` does the sitting (floor, RIG, RIG2) N times and prints each sitting's figures, the machine's load
average around each, and the median of the ratios: the machine is shared, and one sitting can meet a busy
moment.

With --json the last line is {"deadline_miss_ratio", "wake_late_p99_us", "cycle_p99_us", "sensor_to_cmd_p99_us",
"bus_load"} of the first sitting's RIG run with the default scheduling, plus, with --compare-rig or --repeat,
"sittings" (per sitting: each rig's cycle median / p99, misses, sensor-to-command p99, bus loads, the floor's
misses, the ratio) and "cycle_p99_ratio_median"; the line before it ("details: {...}") has medians, maxima,
faults and the "fifo" / "telemetry" runs.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from rigkit import DEFAULT_RIG, cpu_plan, free_port, simulated_rig, start_telemetry

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.system.rtsched import FIXED_WORK_REFERENCE_US, fixed_work, machine_speed, slowdown_limit, wait_until


def machine_floor(duration: float, work_iters: int = 100) -> dict:
    """What this machine gives any 1 kHz Python loop, measured on the controller's core with nothing else of
    ours running: the same absolute-deadline timing as the runtime (sleep, then spin the last 50 us) around
    (a) nothing: deadline misses and wake-up lateness; (b) a fixed, allocation-free workload: its compute
    time's median and p99 (the spread is the machine's, since the work is identical every cycle)."""
    ctrl, _ = cpu_plan()
    old_aff = os.sched_getaffinity(0)
    if ctrl:
        os.sched_setaffinity(0, ctrl)
    a = np.ones(4)

    def work():
        return fixed_work(work_iters, a)

    out = {}
    was = gc.isenabled()
    gc.disable()
    try:
        for name, fn in (("null", None), ("fixed_work", work)):
            T = 1e-3
            nxt = time.monotonic() + T
            end = nxt + duration / 2
            lates, comp, misses, cycles = [], [], 0, 0
            while nxt < end:
                now = wait_until(nxt)  # the loop's own wait
                lates.append((now - nxt) * 1e6)
                if now - nxt > T:
                    sk = int((now - nxt) // T)
                    misses += sk
                    nxt += sk * T
                nxt += T
                cycles += 1
                if fn is not None:
                    c0 = time.perf_counter()
                    fn()
                    comp.append((time.perf_counter() - c0) * 1e6)
            la = np.array(lates)
            r = {
                "deadline_miss_ratio": misses / max(1, cycles + misses),
                "wake_late_median_us": round(float(np.median(la)), 1),
                "wake_late_p99_us": round(float(np.percentile(la, 99)), 1),
                "wake_late_max_us": round(float(la.max()), 1),
            }
            if comp:
                ca = np.array(comp)
                r.update(
                    work_median_us=round(float(np.median(ca)), 1),
                    work_p99_us=round(float(np.percentile(ca, 99)), 1),
                    work_p99_over_median=round(float(np.percentile(ca, 99) / np.median(ca)), 2),
                )
            out[name] = r
    finally:
        if was:
            gc.enable()
        os.sched_setaffinity(0, old_aff)
    return out


def run_once(rig_path: str, duration: float, fifo: bool, telemetry: bool, standin_sched: str = "nice") -> dict:
    rig = load_rig(rig_path)
    if not telemetry:
        rig.raw.pop("telemetry", None)
    tele = None
    old = None
    with simulated_rig(
        rig_path,
        rig,
        make_runtime=Runtime,
        lockstep=False,
        standin_sched=standin_sched,
        log=lambda m: print(f"  {m}", file=sys.stderr),
    ) as (rt, sim):
        try:
            sim.pin_controller()
            if telemetry:
                tele = start_telemetry(rig, rt, port=free_port())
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
            sim_counters = sim.robot_status().get("counters", {})
    s = res["stats"]
    return {
        "deadline_miss_ratio": res["deadline_miss_ratio"],
        "wake_late_p99_us": s.get("wake_late_p99_us"),
        "cycle_p99_us": s.get("cycle_p99_us"),
        "sensor_to_cmd_p99_us": s.get("sensor_to_cmd_p99_us"),
        "bus_load": loads,
        "cycle_median_us": s.get("cycle_median_us"),
        "wake_late_median_us": s.get("wake_late_median_us"),
        "wake_late_max_us": s.get("wake_late_max_us"),
        "cycle_max_us": s.get("cycle_max_us"),
        "sensor_to_cmd_median_us": s.get("sensor_to_cmd_median_us"),
        "cycles": res["cycles"],
        "faults": res["faults"],
        "rms_e_10_30": res["rms_e_10_30"],
        "phases": res.get("phases"),
        "sync_lead_us": res.get("sync_lead_us"),
        "loadcell_rtt_median_us": res.get("loadcell_rtt_median_us"),
        "ready_median_us": res.get("ready_median_us"),
        "sensor_wait_timeouts": res["counters"]["sensor_wait_timeouts"],
        "sim_robot": {k: sim_counters.get(k) for k in ("sync_coalesced", "overruns", "frames_rx")},
    }


def fifo_allowed() -> tuple[bool, str]:
    try:
        old = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        os.sched_setscheduler(0, old[0], old[1])
        return True, ""
    except (PermissionError, OSError) as exc:
        return False, str(exc)


def show(name, r):
    print(
        f"{name:22s} misses {r['deadline_miss_ratio'] * 100:7.3f} %  wake-late median/p99/max "
        f"{r['wake_late_median_us']}/{r['wake_late_p99_us']}/{r['wake_late_max_us']} us  cycle median/p99/max "
        f"{r['cycle_median_us']}/{r['cycle_p99_us']}/{r['cycle_max_us']} us  sensor->cmd median/p99 "
        f"{r['sensor_to_cmd_median_us']}/{r['sensor_to_cmd_p99_us']} us  bus load "
        + ", ".join(f"{k} {v * 100:.1f} %" for k, v in r["bus_load"].items() if v is not None)
        + (f"  FAULTS {r['faults']}" if r["faults"] else ""),
        flush=True,
    )
    sr = r.get("sim_robot") or {}
    print(
        f"{'':22s} load-cell SYNC lead {r.get('sync_lead_us')} us (measured round trip median "
        f"{r.get('loadcell_rtt_median_us')} us, cycle ready for it {r.get('ready_median_us')} us after its "
        f"deadline; {r.get('sensor_wait_timeouts')} cycles ran on the previous answer); "
        f"simulated robot: {sr.get('sync_coalesced')} stale SYNCs "
        f"skipped, {sr.get('overruns')} late rounds",
        flush=True,
    )
    if r.get("phases"):
        print(
            f"{'':22s} phases median/p99/max us: "
            + ", ".join(f"{k} {v['median_us']}/{v['p99_us']}/{v['max_us']}" for k, v in r["phases"].items()),
            flush=True,
        )


def _floor_line(floor) -> None:
    nl, fw = floor["null"], floor["fixed_work"]
    print(
        f"{'machine floor':22s} null 1 kHz loop: misses {nl['deadline_miss_ratio'] * 100:.3f} %, wake-late "
        f"median/p99/max {nl['wake_late_median_us']}/{nl['wake_late_p99_us']}/{nl['wake_late_max_us']} us; "
        f"fixed work median/p99 {fw['work_median_us']}/{fw['work_p99_us']} us "
        f"(p99/median {fw['work_p99_over_median']})",
        flush=True,
    )


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def _brief(r: dict) -> dict:
    """The figures of one run that a sitting's summary keeps."""
    return {
        "cycle_median_us": r["cycle_median_us"],
        "cycle_p99_us": r["cycle_p99_us"],
        "deadline_miss_ratio": r["deadline_miss_ratio"],
        "sensor_to_cmd_p99_us": r["sensor_to_cmd_p99_us"],
        "bus_load": r["bus_load"],
        "faults": r["faults"],
        "load_before": r.get("load_before"),
        "load_after": r.get("load_after"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(DEFAULT_RIG))
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-fifo", action="store_true")
    ap.add_argument(
        "--standin-sched",
        choices=("mixed", "nice", "fifo", "none"),
        default="fifo",
        help="scheduling of the hub and simulated robot on their core (default SCHED_FIFO 40)",
    )
    ap.add_argument(
        "--floor-duration",
        type=float,
        default=20.0,
        help="seconds of the machine-floor measurement (null loop, fixed work); 0 skips it",
    )
    ap.add_argument(
        "--telemetry-compare", action="store_true", help="also run with telemetry on, to compare cycle p99 with it off"
    )
    ap.add_argument(
        "--compare-rig",
        default=None,
        help="a second rig run in the same sitting; prints the ratio of the cycle compute p99s, RIG / COMPARE_RIG",
    )
    ap.add_argument("--repeat", type=int, default=1, help="sittings (floor, rig, compare rig), each reported")
    args = ap.parse_args(argv)
    if args.duration <= 0:
        ap.error("--duration must be > 0")
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    print(f"{'machine load':22s} load average (1, 5, 15 min) {_load()} on {os.cpu_count()} CPUs", flush=True)
    speed = machine_speed(0.5)
    print(
        f"{'machine speed':22s} fixed work {speed['fixed_work_median_us']} us in a tight loop, "
        f"{speed['slowdown']}x the reference (the real-time rig needs <= {slowdown_limit():g}x)",
        flush=True,
    )
    sittings = []
    out = None
    for rep in range(args.repeat):
        if args.repeat > 1:
            print(f"--- sitting {rep + 1} of {args.repeat}", flush=True)
        floor = None
        if args.floor_duration > 0:
            floor = machine_floor(args.floor_duration)
            _floor_line(floor)
        load0 = _load()
        r = run_once(args.rig, args.duration, fifo=False, telemetry=False, standin_sched=args.standin_sched)
        r["load_before"], r["load_after"] = load0, _load()
        show(f"{Path(args.rig).stem}", r)
        sit = {"rig": _brief(r), "floor_miss_ratio": None if floor is None else floor["null"]["deadline_miss_ratio"]}
        if floor is not None:
            sit["floor_wake_late_p99_us"] = floor["null"]["wake_late_p99_us"]
            sit["fixed_work_median_us"] = floor["fixed_work"]["work_median_us"]
        if out is None:
            out = r
            out["standin_sched"] = args.standin_sched
            out["machine_speed"] = speed
            if floor is not None:
                out["machine_floor"] = floor
        if args.compare_rig:
            load0 = _load()
            c = run_once(args.compare_rig, args.duration, fifo=False, telemetry=False, standin_sched=args.standin_sched)
            c["load_before"], c["load_after"] = load0, _load()
            show(f"{Path(args.compare_rig).stem}", c)
            sit["compare"] = _brief(c)
            if r["cycle_p99_us"] and c["cycle_p99_us"]:
                sit["cycle_p99_ratio"] = round(r["cycle_p99_us"] / c["cycle_p99_us"], 3)
                sit["cycle_median_ratio"] = round((r["cycle_median_us"] or 0.0) / c["cycle_median_us"], 3)
                print(
                    f"{'ratio':22s} cycle compute {Path(args.rig).stem} / {Path(args.compare_rig).stem}: "
                    f"median {sit['cycle_median_ratio']}, p99 {sit['cycle_p99_ratio']}",
                    flush=True,
                )
            if rep == 0:
                out["compare"] = c
        sittings.append(sit)
    if not args.no_fifo:
        ok, why = fifo_allowed()
        if ok:
            out["fifo"] = run_once(
                args.rig, args.duration, fifo=True, telemetry=False, standin_sched=args.standin_sched
            )
            show("SCHED_FIFO 50", out["fifo"])
        else:
            print(f"SCHED_FIFO not allowed here: {why}")
    if args.telemetry_compare:
        out["telemetry"] = run_once(
            args.rig, args.duration, fifo=False, telemetry=True, standin_sched=args.standin_sched
        )
        show("telemetry on", out["telemetry"])
        ratio = out["telemetry"]["cycle_p99_us"] / out["cycle_p99_us"]
        out["telemetry"]["cycle_p99_ratio_on_off"] = round(ratio, 3)
        print(f"cycle p99 telemetry on / off: {ratio:.3f}")
    ratios = [s["cycle_p99_ratio"] for s in sittings if s.get("cycle_p99_ratio")]
    if args.compare_rig or args.repeat > 1:
        out["sittings"] = sittings
        if ratios:
            out["cycle_p99_ratio_median"] = round(float(np.median(ratios)), 3)
            med = out["cycle_p99_ratio_median"]
            print(f"{'ratio':22s} cycle compute p99, median over {len(ratios)} sitting(s): {med}")
    if args.compare_rig:
        print(
            "targets: cycle compute p99 <= 2x the compare rig's, deadline misses within 0.05 % of the null loop's "
            "in the same sitting, sensor-to-command p99 <= 300 us, every bus <= 70 %"
        )
    else:
        print(
            "targets: deadline misses <= 0.1 %, cycle p99 <= 200 us, sensor-to-command p99 <= 300 us, every bus <= 70 %"
        )
    # the cycle against the machine's fixed workload, measured in this run: a figure to compare runs on machines
    # of different speed (Python code scales about as the fixed work does)
    floor = out.get("machine_floor")
    fw_med = (floor or {}).get("fixed_work", {}).get("work_median_us") or speed["fixed_work_median_us"]
    if out.get("cycle_p99_us") and fw_med:
        r99, r50 = out["cycle_p99_us"] / fw_med, (out.get("cycle_median_us") or 0.0) / fw_med
        out["cycle_over_fixed_work"] = {"median": round(r50, 3), "p99": round(r99, 3), "fixed_work_median_us": fw_med}
        print(
            f"cycle / fixed work of this run ({fw_med} us): median {r50:.2f}, p99 {r99:.2f} (the reference "
            f"machine's fixed work is {FIXED_WORK_REFERENCE_US:.0f} us; the target p99 of 200 us is "
            f"{200 / FIXED_WORK_REFERENCE_US:.2f} of it)"
        )
    print(f"{'machine load':22s} load average at the end {_load()}", flush=True)
    if args.json:
        print("details:", json.dumps(out))
        keys = ("deadline_miss_ratio", "wake_late_p99_us", "cycle_p99_us", "sensor_to_cmd_p99_us", "bus_load")
        last = {k: out[k] for k in keys}
        for k in ("sittings", "cycle_p99_ratio_median"):
            if k in out:
                last[k] = out[k]
        print(json.dumps(last))
    return 0


if __name__ == "__main__":
    sys.exit(main())
