"""Telemetry on vs off, in one run of this script: the 1 kHz loop in real time against the simulated robot (hub,
simulated robot and controller as three processes on this machine), once without telemetry and once (or more)
with the telemetry publisher (by default the publisher process, ``[telemetry] process = true``; ``--publisher
thread`` for the in-process thread) publishing on loopback Zenoh and a `cdpr-rt record` subscriber connected, as
a rig engineer would record. Prints cycle compute median / p99 / max per mode, wake-up lateness, deadline misses,
sensor-to-command p99, what the telemetry sent/dropped and what the recorder got, and the p99 ratio on / off
(target: within 10 %).

    python bench/loop_telemetry.py [--duration 25] [--modes off,100hz,1khz,100hz+viewer] [--rounds 1]
                                   [--no-subscriber]
                                   [--publisher process|thread] [--telemetry-cpus auto|loop|other]
                                   [--switch-interval S] [--json]

Modes: ``off`` (no telemetry thread), ``100hz`` (the rig file's rate: state decimated to 100 Hz),
``1khz`` (every sample); ``100hz+viewer`` / ``1khz+viewer``: the same with `cdpr-rt foxglove` serving a viewer
(bench/foxglove_viewer.py, subscribed to every channel) on the stand-in core. ``--rounds N`` repeats the
sequence of modes N times (interleaved, so a drift of the machine's load hits every mode alike) and reports each
mode's median of its rounds' p99s and their min-max (the run-to-run spread).
With --json the last line is ``{"modes": {mode: {...}}, "ratio_p99_on_off": {mode: r}, "machine": {...}}``.

The hub and the simulated robot are pinned to the first core and the controller to the others (SimRig's CPU
plan). With ``--publisher thread`` the telemetry thread and Zenoh's threads are threads of the controller process
(they share the GIL); started after the pinning they also share the loop's core. With the
publisher process (default) only the shared-memory ring is in the loop's process; ``--telemetry-cpus auto``
(default) puts the child on the stand-in core as `cdpr-rt run` does, and threads on the loop's core;
``loop`` / ``other`` force the loop's core / the stand-in core. The recorder runs on the stand-in core.
``--switch-interval S`` sets Python's GIL switch interval for every mode.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rigkit import (
    DEFAULT_RIG,
    ROOT,
    cli_command,
    cpu_plan,
    free_port,
    pin_controller,
    simulated_rig,
    start_telemetry,
    stop_process,
)

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime

MODES = {"off": None, "100hz": 100.0, "1khz": 0.0, "100hz+viewer": 100.0, "1khz+viewer": 0.0}
try:
    ALL_CPUS = os.sched_getaffinity(0)
except (AttributeError, OSError):
    ALL_CPUS = None


def run_mode(
    rig_path: str,
    duration: float,
    state_hz,
    subscriber: bool,
    workdir: Path,
    telemetry_cpus: str = "loop",
    publisher: str = "process",
    viewer: bool = False,
) -> dict:
    rig = load_rig(rig_path)
    rig.raw.pop("telemetry", None)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    if state_hz is not None:
        rig.raw["telemetry"] = {
            "listen": [ep],
            "state_hz": state_hz,
            "stats_hz": 10.0,
            "process": publisher == "process",
        }
    workdir.mkdir(parents=True, exist_ok=True)
    # every mode starts from the same CPU plan: the previous mode pinned this thread to the controller core, and
    # SimRig plans from the current affinity (one core left = no plan: hub and robot would join the loop's core)
    if ALL_CPUS:
        os.sched_setaffinity(0, ALL_CPUS)
    tele = None
    tele_stopped = False
    rec = None
    rec_out = None
    fox = fox_out = view = view_out = None

    def before_robot(rt):
        # the controller's core first, so the telemetry and Zenoh threads started next share it (as in
        # `cdpr-rt run`); telemetry and recorder before the robot, so run() starts right after the robot is up
        # (in real time the loop trips "no vision pose while arming" at its first cycle if the UDP buffer holds
        # only stale poses)
        nonlocal tele, rec, rec_out, fox, fox_out, view, view_out
        _, standin = cpu_plan()
        if telemetry_cpus == "other" and standin:
            os.sched_setaffinity(0, standin)  # threads started now inherit the stand-in core
        else:
            pin_controller()
        if state_hz is not None:
            tele = start_telemetry(rig, rt)
            if subscriber:
                rec_out = open(workdir / "record.out", "w+")
                rec = subprocess.Popen(
                    cli_command(
                        "record", "--connect", ep, "--out", workdir / "bench.mcap", "--until-end", "--wait", "60"
                    ),
                    cwd=ROOT,
                    stdout=rec_out,
                    stderr=subprocess.DEVNULL,
                    stdin=subprocess.DEVNULL,
                )
                if standin:
                    try:
                        os.sched_setaffinity(rec.pid, standin)
                    except OSError:
                        pass
                if not tele.wait_for_subscribers(60):
                    raise RuntimeError("the recorder did not subscribe")
            if viewer:
                fox, fox_out, view, view_out = start_viewer(ep, workdir, standin)
        if ALL_CPUS:
            os.sched_setaffinity(0, ALL_CPUS)
        pin_controller()  # the loop's thread (this one) on the controller core

    try:
        with simulated_rig(
            rig_path, rig, make_runtime=Runtime, lockstep=False, workdir=workdir, before_robot=before_robot
        ) as (rt, sim):
            try:
                res = rt.run(duration)
            finally:
                if tele is not None:
                    tele.stop()  # before the stand-ins stop
                    tele_stopped = True
    finally:
        if tele is not None and not tele_stopped:  # the set-up before the robot failed
            tele.stop()
        for p in (view, fox):  # the viewer first: it prints what it got, then the server its summary
            if p is not None:
                stop_process(p, first=signal.SIGINT)
        if rec is not None:
            try:
                rec.wait(60)
            except subprocess.TimeoutExpired:
                os.kill(rec.pid, signal.SIGINT)
                try:
                    rec.wait(10)
                except subprocess.TimeoutExpired:
                    os.kill(rec.pid, signal.SIGKILL)
                    rec.wait(10)
    s = res["stats"]
    out = {
        "cycles": res["cycles"],
        "deadline_miss_ratio": res["deadline_miss_ratio"],
        "faults": res["faults"],
        "cycle_median_us": s.get("cycle_median_us"),
        "cycle_p99_us": s.get("cycle_p99_us"),
        "cycle_max_us": s.get("cycle_max_us"),
        "wake_late_median_us": s.get("wake_late_median_us"),
        "wake_late_p99_us": s.get("wake_late_p99_us"),
        "sensor_to_cmd_p99_us": s.get("sensor_to_cmd_p99_us"),
        "phase_mean_us": res.get("phase_mean_us"),
    }
    if tele is not None:
        c = tele.counters()
        out["telemetry"] = {k: c[k] for k in ("sent", "dropped", "decimated", "ring_dropped", "events_sent")}
    if rec_out is not None:
        rec_out.seek(0)
        lines = rec_out.read().strip().splitlines()
        rec_out.close()
        try:
            summ = json.loads(lines[-1])
            out["recorder"] = {k: summ.get(k) for k in ("samples", "gaps", "malformed", "last_seq")}
        except (IndexError, ValueError):
            out["recorder"] = None
    for key, fh in (("viewer", view_out), ("foxglove", fox_out)):
        if fh is not None:
            fh.seek(0)
            lines = fh.read().strip().splitlines()
            fh.close()
            try:
                out[key] = json.loads(lines[-1])
            except (IndexError, ValueError):
                out[key] = None
    if out.get("foxglove"):
        out["foxglove"] = {k: out["foxglove"].get(k) for k in ("samples", "gaps", "server")}
    return out


def start_viewer(ep, workdir: Path, standin):
    """`cdpr-rt foxglove` on a free port and a viewer (bench/foxglove_viewer.py) subscribed to every channel, both
    on the stand-in core; returns once the viewer's subscription is in place."""
    port = free_port()
    fox_out = open(workdir / "foxglove.out", "w+")
    fox = subprocess.Popen(
        cli_command("foxglove", "--connect", ep, "--port", port, "--wait", "60"),
        cwd=ROOT,
        stdout=fox_out,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )
    view_out = open(workdir / "viewer.out", "w+")
    view = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("foxglove_viewer.py")), str(port)],
        cwd=ROOT,
        stdout=view_out,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )
    for p in (fox, view):
        if standin:
            try:
                os.sched_setaffinity(p.pid, standin)
            except OSError:
                pass
    end = time.monotonic() + 90
    while "subscribed" not in (workdir / "viewer.out").read_text():
        if view.poll() is not None or fox.poll() is not None or time.monotonic() > end:
            stop_process(view)
            stop_process(fox)
            raise RuntimeError("the Foxglove viewer did not subscribe")
        time.sleep(0.05)
    return fox, fox_out, view, view_out


def show(name, r):
    tel = r.get("telemetry")
    extra = ""
    if tel:
        extra = f"  sent {tel['sent']} dropped {tel['dropped']}"
        if r.get("recorder"):
            extra += f"  recorded {r['recorder']['samples']} gaps {r['recorder']['gaps']}"
        if r.get("viewer"):
            srv = (r.get("foxglove") or {}).get("server") or {}
            extra += f"  viewer got {r['viewer']['frames']} frames, dropped {srv.get('dropped')}"
    print(
        f"{name:6s} cycle median/p99/max {r['cycle_median_us']}/{r['cycle_p99_us']}/{r['cycle_max_us']} us  "
        f"wake-late median/p99 {r['wake_late_median_us']}/{r['wake_late_p99_us']} us  misses "
        f"{r['deadline_miss_ratio'] * 100:.3f} %  sensor->cmd p99 {r['sensor_to_cmd_p99_us']} us"
        + extra
        + (f"  FAULTS {r['faults']}" if r["faults"] else ""),
        flush=True,
    )


def machine() -> dict:
    info = {"cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()]}
    try:
        info["affinity"] = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        pass
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(DEFAULT_RIG))
    ap.add_argument("--duration", type=float, default=25.0, help="trajectory seconds per mode (default 25)")
    ap.add_argument("--modes", default="off,100hz,1khz", help=f"comma-separated, from {', '.join(MODES)}")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--no-subscriber", action="store_true", help="telemetry on without a recorder connected")
    ap.add_argument(
        "--switch-interval",
        type=float,
        default=None,
        metavar="S",
        help="sys.setswitchinterval(S) for every mode (Python's default is 0.005 s)",
    )
    ap.add_argument(
        "--publisher",
        choices=("process", "thread"),
        default="process",
        help="telemetry publisher: a child process (default, [telemetry] process = true) or a thread "
        "of the loop's process",
    )
    ap.add_argument(
        "--telemetry-cpus",
        choices=("auto", "loop", "other"),
        default="auto",
        help="where the publisher (and its Zenoh threads) runs: auto (default) = as cdpr-rt run places "
        "it (process: the stand-in core; thread: the loop's core), loop, or other (stand-in core)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.switch_interval is not None:
        if not 0 < args.switch_interval <= 0.1:
            ap.error("--switch-interval must be in (0, 0.1] s")
        sys.setswitchinterval(args.switch_interval)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        ap.error(f"--modes: unknown {bad}; choose from {', '.join(MODES)}")
    if "off" not in modes:
        ap.error("--modes must include 'off' (the reference)")
    if not 0 < args.duration <= 3600 or args.rounds < 1:
        ap.error("--duration must be in (0, 3600] s and --rounds >= 1")
    before = machine()
    before["switch_interval_s"] = sys.getswitchinterval()
    if args.telemetry_cpus == "auto":
        args.telemetry_cpus = "other" if args.publisher == "process" else "loop"
    before["telemetry_cpus"] = args.telemetry_cpus
    before["publisher"] = args.publisher
    print(f"machine: {before}", flush=True)
    runs = {m: [] for m in modes}
    with tempfile.TemporaryDirectory(prefix="cdpr-bench-") as tmp:
        for rnd in range(args.rounds):
            for m in modes:
                r = run_mode(
                    args.rig,
                    args.duration,
                    MODES[m],
                    not args.no_subscriber,
                    Path(tmp) / f"{m}{rnd}",
                    args.telemetry_cpus,
                    args.publisher,
                    m.endswith("+viewer"),
                )
                runs[m].append(r)
                show(m, r)
    after = machine()

    def med(m, key):
        vals = [r[key] for r in runs[m] if r[key] is not None]
        return round(statistics.median(vals), 1) if vals else None

    def spread(m, key):
        """[min, max] of the rounds' values: the run-to-run spread of the figure on this machine."""
        vals = [r[key] for r in runs[m] if r[key] is not None]
        return [round(min(vals), 1), round(max(vals), 1)] if vals else None

    summary = {}
    for m in modes:
        summary[m] = {
            "cycle_median_us": med(m, "cycle_median_us"),
            "cycle_p99_us": med(m, "cycle_p99_us"),
            "cycle_p99_spread_us": spread(m, "cycle_p99_us"),
            "wake_late_p99_us": med(m, "wake_late_p99_us"),
            "deadline_miss_ratio": statistics.median(r["deadline_miss_ratio"] for r in runs[m]),
            "sensor_to_cmd_p99_us": med(m, "sensor_to_cmd_p99_us"),
            "faults": sum(len(r["faults"]) for r in runs[m]),
            "rounds": runs[m],
        }
    ref = summary["off"]["cycle_p99_us"] if "off" in summary else None
    ratios = {m: round(summary[m]["cycle_p99_us"] / ref, 3) for m in modes if m != "off" and ref}
    print(
        f"\n{'mode':12s} {'median':>8s} {'p99':>8s} {'p99 min-max':>15s}  "
        f"(cycle compute, us; median of {args.rounds} round(s), min-max over the rounds)"
    )
    for m in modes:
        lo, hi = summary[m]["cycle_p99_spread_us"] or (float("nan"), float("nan"))
        print(
            f"{m:12s} {summary[m]['cycle_median_us']:8.1f} {summary[m]['cycle_p99_us']:8.1f} {lo:7.1f}-{hi:<7.1f}"
            + (f"   p99 on/off {ratios[m]:.3f}" if m in ratios else "")
        )
    print("target: telemetry on within 10 % of off (p99 ratio <= 1.10)")
    print(f"machine after: {after}")
    if args.json:
        print(
            json.dumps(
                {
                    "modes": summary,
                    "ratio_p99_on_off": ratios,
                    "duration_s": args.duration,
                    "subscriber": not args.no_subscriber,
                    "machine": {"before": before, "after": after},
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
