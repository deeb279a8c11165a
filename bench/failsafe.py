"""The fail-safe chain on the real-time simulated rig: what happens to the robot when its controller dies, freezes
or stops, measured in the simulated robot's own clock.

    nice python bench/failsafe.py [--protocol cia402|odrive] [--lockstep] [--cases kill,stop,freeze,graceful,fault]
                                  [--at 8] [--json]

For each case a fresh simulated rig is started apart from the controller (`cdpr-rt sim-rig`, real time, the robot
inside the hub, its fail-safe log on), then the controller (`cdpr-rt run --connect-sim`), and at --at s of the
circle (after "pretension reached ... running") the event:

- kill: SIGKILL of the controller; stop: SIGSTOP (SIGKILL + SIGCONT at the end); freeze: the loop blocked
  inside its cycle (`cdpr-rt run --inject-freeze`, then SIGUSR2);
- graceful: SIGTERM (the controller's stop: hold, ramp down, disable); fault: the load cells go silent (the
  simulated robot's control channel), the supervisor's sensor timeout and safe action (--lockstep: the vision
  feed stops instead, since a lockstep loop takes silent load cells for a robot gone and waits for them).

Figures, from the simulated robot's log (sim_bus.sim_robot.failsafe_figures): stop_ms from the event to the last
drive leaving OPERATION ENABLED / CLOSED_LOOP_CONTROL (null: some drive never did), excursion_mm how far the
end-effector moved in the 2 s after the event, min_tension the lowest true cable tension in those 2 s, slack_ms
how long some cable was at 0 N in them, end_min_tension the lowest tension over their last 0.5 s, drives_after the
drives' last states. Progress on stderr; with --json the last line is
{"cases": {NAME: {"stop_ms", "excursion_mm", "min_tension", "slack_ms", "end_min_tension", "drives_after"}}}.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rigkit import ROOT, cli_command, drain_lines, free_port, free_udp_port, stop_process, wait_line

from sim_bus.sim_robot import SimRobotControl, failsafe_figures, read_trace

RIGS = {"cia402": ROOT / "config" / "sim_planar4.toml", "odrive": ROOT / "config" / "sim_planar4_odrive.toml"}
CASES = ("kill", "stop", "freeze", "graceful", "fault")


def _log(msg):
    print(f"failsafe: {msg}", file=sys.stderr, flush=True)


def _until(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError(f"no {what} within {timeout:.0f} s")
        time.sleep(0.05)


def run_case(case: str, rig_path: Path, at: float, after: float = 3.0, lockstep: bool = False) -> dict:
    d = Path(tempfile.mkdtemp(prefix=f"failsafe-{case}-"))
    sock, trace = str(d / "hub.sock"), str(d / "trace.jsonl")
    rig_log = open(d / "sim_rig.log", "wb")
    ls = ["--lockstep", "--vision-port", str(free_udp_port())] if lockstep else []
    rig = subprocess.Popen(
        cli_command("sim-rig", "--rig", rig_path, "--socket", sock, "--trace", trace, *ls),
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=rig_log,
    )
    ctl_cmd = cli_command(
        "run",
        "--rig",
        rig_path,
        "--connect-sim",
        sock,
        "--duration",
        at + after + 10.0,
        "--quiet",
        "--telemetry-port",
        free_port(),
        *ls,
    )
    if case == "freeze":
        ctl_cmd.append("--inject-freeze")
    ctl = None
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while not os.path.exists(sock + ".simctl" if lockstep else sock):
            if rig.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"sim-rig did not start: {(d / 'sim_rig.log').read_text()[-2000:]}")
            time.sleep(0.05)
        ctl = subprocess.Popen(
            ctl_cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        if not wait_line(ctl, "pretension reached", 120, lines):
            raise RuntimeError("the controller did not reach its trajectory: " + "\n".join(lines[-20:]))
        robot = SimRobotControl(sock, timeout=5.0)
        if lockstep:  # the circle's time is the robot's sim time
            t_run = robot.status()["t"]
            _until(lambda: drain_lines(ctl, lines) or robot.status()["t"] >= t_run + at, 600, f"sim time {at} s")
        else:
            t_run = time.monotonic()
            while time.monotonic() < t_run + at:
                drain_lines(ctl, lines)
                time.sleep(0.05)
        t_ev = robot.status()["t"]
        if case == "kill":
            ctl.kill()
        elif case == "stop":
            os.kill(ctl.pid, signal.SIGSTOP)
        elif case == "freeze":
            os.kill(ctl.pid, signal.SIGUSR2)
        elif case == "graceful":
            ctl.terminate()
        elif case == "fault" and lockstep:
            # lockstep: silent load cells are a robot gone (the loop waits 30 s of wall time for them, then
            # stops at once); a stopped vision feed trips the supervisor after [safety] vision_timeout of sim time
            robot.stop_vision(True)
        elif case == "fault":
            robot.silence_loadcells(True)
        if lockstep and case in ("stop", "freeze"):
            time.sleep(0.5)  # a cycle in flight completes; then the robot's time stands still
            t_ev = robot.status()["t"]
        _log(f"{case}: event at robot t = {t_ev:.3f} s")
        if not lockstep:
            time.sleep(after)
        elif case == "kill":  # the robot free-runs once the controller's hub clients are gone
            _until(lambda: robot.status()["free_runs"] >= 1, 120, "free run after the controller's death")
            t_ev = [e for e in robot.status()["events"] if "free_run" in e][0]["t"]  # where its time stood
        elif case in ("stop", "freeze"):  # alive, silent: the robot is told to run on its own
            robot.free_run(after)
        else:  # the controller keeps the time going, then exits: free run
            _until(
                lambda: (
                    drain_lines(ctl, lines)
                    or robot.status()["t"] >= t_ev + after
                    or (ctl.poll() is not None and robot.status()["free_runs"] >= 1)
                ),
                600,
                "the stop's outcome",
            )
        st = robot.status()
        robot.close()
    finally:
        if ctl is not None and ctl.poll() is None:
            ctl.kill()
            try:
                os.kill(ctl.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        if ctl is not None:
            ctl.wait(20)
            drain_lines(ctl, lines)
            ctl.stderr.close()
        stop_process(rig, timeout=30)
        rig_log.close()
    events, samples = read_trace(trace)
    fig = failsafe_figures(events, samples, t_ev, n=len(st["drive_states"]))
    fig["controller_tail"] = [x for x in lines if "FAULT" in x or "fault" in x][-3:]
    fig["dir"] = str(d)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--protocol", choices=sorted(RIGS), default="cia402")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="the simulated rig in lockstep (events in sim time; the robot free-runs after a kill, "
        "a SIGSTOP or a freeze: sim_bus.sim_robot.SimRobot.free_run)",
    )
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    p.add_argument("--at", type=float, default=8.0, help="event time, s of the circle")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        p.error(f"unknown case(s) {bad}; choose from {CASES}")
    out = {}
    for c in cases:
        _log(f"{a.protocol} {c}: starting")
        try:
            fig = run_case(c, RIGS[a.protocol], a.at, lockstep=a.lockstep)
        except Exception as exc:  # noqa: BLE001 - one broken case is reported, the others still run
            _log(f"{c}: {type(exc).__name__}: {exc}")
            out[c] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        _log(
            f"{c}: stop {fig['stop_ms']} ms, excursion {fig['excursion_mm']} mm, min tension "
            f"{fig['min_tension']} N (slack {fig['slack_ms']} ms, {fig['end_min_tension']} N at the end), drives "
            f"{fig['drives_after']} ({fig['dir']})"
        )
        keys = ("stop_ms", "excursion_mm", "min_tension", "slack_ms", "end_min_tension", "drives_after")
        out[c] = {k: fig[k] for k in keys}
        if fig["enabled_at_event"] < len(fig["drives_after"]):
            # the controller had stopped (a sensor timeout on a loaded machine) before the event: no figure
            out[c]["invalid"] = f"only {fig['enabled_at_event']} drives enabled at the event"
            _log(f"{c}: INVALID, the drives were not all enabled at the event (controller: {fig['controller_tail']})")
    if a.json:
        print(json.dumps({"protocol": a.protocol, "mode": "lockstep" if a.lockstep else "realtime", "cases": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
