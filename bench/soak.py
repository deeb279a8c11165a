"""Soak: the README main job's rig (config/sim_planar4.toml) in real time for M minutes, with the resident memory
(VmRSS) of every process it starts sampled every few seconds.

    python bench/soak.py --minutes 10 [--interval 5] [--robot-process] [--relaxed-safety] [--json]

It runs `cdpr-rt run --rig RIG --realtime --duration 60M --json --quiet --telemetry-port PORT` (the circle
trajectory repeats: it is periodic) and finds the processes it started by walking /proc from that one: the
controller, the sim_bus hub (with the simulated robot inside it, as `cdpr-rt run` starts it in real time; with
--robot-process the robot is a process of its own), the telemetry process and multiprocessing's resource
tracker. Progress goes to stderr: one line per sample and the run's own log.

A supervisor fault ends the run (and so the soak) as it ends the main job. On a machine shared with other work
the real-time stand-ins now and then stall for more than the rig's 100 ms sensor limits, and tensions that
arrive late make slack cables; --relaxed-safety runs a rig file that extends the chosen one with the triggers
this sets off out of the way (RELAXED_SAFETY: sensor timeouts of 1-1.5 s, no overrun, tension, saturation,
workspace or tracking limit in practice). The memory behaviour is the same code; the result names the mode
("rig"). Not for a real rig.

Growth is measured from one minute after the trajectory started ("pretension reached"), when start-up,
imports and the preallocated buffers are resident, to the last sample before the run ended: `rss_growth_mb`
is RSS(end) - RSS(1 min) per process, `rss_max_growth_mb` max(RSS after 1 min) - RSS(1 min). The last line
(--json) is {"minutes", "rss_growth_mb": {process: MB}, "rss_max_growth_mb", "rss_mb_at_1min", "cycles",
"faults", "samples"}. Target: no process grows by more than 2 MB after its first minute in a 10-minute run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from rigkit import DEFAULT_RIG, ROOT, cli_command, free_port, stop_process

# --relaxed-safety: the triggers a stalled stand-in on a busy machine sets off (sensor silence, overruns, and the
# slack cables and tracking error that stale tensions make), out of the way of a memory soak
RELAXED_SAFETY = {
    "loadcell_timeout": 1.0,
    "drive_timeout": 1.0,
    "vision_timeout": 1.5,
    "overrun_limit": 1000000,
    "max_error": 10.0,
    "tension_cycles": 1000000,
    "saturation_time": 1e6,
    "infeasible_cycles": 1000000,
}


def rss_kb(pid: int) -> int | None:
    """VmRSS of a process (kB), None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _ppid_and_cmd(pid: int):
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return None, ""
    # the command name in (...) may hold spaces: the ppid is the second field after its closing parenthesis
    return int(stat[stat.rindex(")") + 2 :].split()[1]), cmd


def descendants(root: int) -> dict[int, str]:
    """{pid: command line} of root and every process below it."""
    procs = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            ppid, cmd = _ppid_and_cmd(int(d))
            if ppid is not None:
                procs[int(d)] = (ppid, cmd)
    out = {root: procs.get(root, (0, ""))[1]}
    grew = True
    while grew:
        grew = False
        for pid, (ppid, cmd) in procs.items():
            if ppid in out and pid not in out:
                out[pid] = cmd
                grew = True
    return out


def label(pid: int, cmd: str, root: int) -> str:
    if pid == root:
        return "controller"
    if "resource_tracker" in cmd:
        return "resource_tracker"
    if "multiprocessing" in cmd or "spawn_main" in cmd:
        return "telemetry"
    if "sim-robot" in cmd:
        return "hub_robot" if "--host-hub" in cmd else "sim_robot"
    if "sim_bus.hub" in cmd or "hub" in cmd:
        return "hub"
    return f"pid{pid}"


def analyse(samples: list, t_run0: float | None, t_end: float | None) -> dict:
    """samples: [(t, {name: rss_kb})]; growth from the first sample >= t_run0 + 60 s to the last one < t_end."""
    base_t = (t_run0 if t_run0 is not None else (samples[0][0] if samples else 0.0)) + 60.0
    during = [(t, r) for t, r in samples if t >= base_t and (t_end is None or t < t_end)]
    growth, max_growth, at1 = {}, {}, {}
    if not during:
        return {"rss_growth_mb": growth, "rss_max_growth_mb": max_growth, "rss_mb_at_1min": at1}
    names = sorted({n for _, r in during for n in r})
    for n in names:
        vals = [r[n] for _, r in during if r.get(n) is not None]
        if not vals:
            continue
        at1[n] = round(vals[0] / 1024, 2)
        growth[n] = round((vals[-1] - vals[0]) / 1024, 2)
        max_growth[n] = round((max(vals) - vals[0]) / 1024, 2)
    return {"rss_growth_mb": growth, "rss_max_growth_mb": max_growth, "rss_mb_at_1min": at1}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="trajectory minutes (default 10)")
    ap.add_argument("--interval", type=float, default=5.0, help="seconds between RSS samples (default 5)")
    ap.add_argument("--rig", default=str(DEFAULT_RIG))
    ap.add_argument(
        "--robot-process",
        action="store_true",
        help="the simulated robot in its own process (CDPR_ROBOT_IN_HUB=0), so that its RSS is its own",
    )
    ap.add_argument(
        "--relaxed-safety",
        action="store_true",
        help="sensor timeouts of 1-1.5 s and no overrun limit (a machine shared with other work)",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (0.0 < args.minutes <= 24 * 60):
        ap.error("--minutes must be in (0, 1440]")
    env = dict(os.environ)
    if args.robot_process:
        env["CDPR_ROBOT_IN_HUB"] = "0"
    rig = args.rig
    tmpdir = None
    if args.relaxed_safety:
        tmpdir = tempfile.mkdtemp(prefix="cdpr-soak-")
        tmp = Path(tmpdir) / "soak_rig.toml"
        tmp.write_text(
            f"extends = {json.dumps(str(Path(rig).resolve()))}\n\n[safety]\n"
            + "".join(f"{k} = {v}\n" for k, v in RELAXED_SAFETY.items())
        )
        rig = str(tmp)
    cmd = cli_command(
        "run",
        "--rig",
        rig,
        "--realtime",
        "--duration",
        f"{args.minutes * 60:g}",
        "--json",
        "--quiet",
        "--telemetry-port",
        free_port(),
    )
    print(f"soak: {' '.join(cmd)}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    marks = {}
    lines_out = []

    def read_err():
        for line in proc.stderr:
            now = time.monotonic() - t0
            if "pretension reached" in line and "run0" not in marks:
                marks["run0"] = now
            if line.startswith("summary:") and "end" not in marks:
                marks["end"] = now
            print(f"  [{now:7.1f} s] {line.rstrip()}", file=sys.stderr, flush=True)

    def read_out():
        for line in proc.stdout:
            lines_out.append(line)

    threads = [threading.Thread(target=read_err, daemon=True), threading.Thread(target=read_out, daemon=True)]
    for th in threads:
        th.start()
    samples = []
    names_of: dict[int, str] = {}
    try:
        next_t = time.monotonic()
        while proc.poll() is None:
            now = time.monotonic()
            if now >= next_t:
                next_t += args.interval
                for pid, c in descendants(proc.pid).items():
                    if pid not in names_of:
                        names_of[pid] = label(pid, c, proc.pid)
                row = {}
                for pid, name in names_of.items():
                    r = rss_kb(pid)
                    if r is not None:
                        row[name] = r
                t = now - t0
                if "end" not in marks:  # after the summary line the processes are being stopped
                    samples.append((t, row))
                print(
                    f"soak: t = {t:7.1f} s  RSS MB " + "  ".join(f"{n} {v / 1024:.1f}" for n, v in sorted(row.items())),
                    file=sys.stderr,
                    flush=True,
                )
            time.sleep(min(0.5, max(0.0, next_t - time.monotonic())))
    except KeyboardInterrupt:
        proc.terminate()
    finally:
        stop_process(proc, timeout=60, kill_wait=10)
        for th in threads:
            th.join(5)
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
    run = {}
    for line in reversed(lines_out):
        try:
            run = json.loads(line)
            break
        except ValueError:
            continue
    out = {
        "minutes": args.minutes,
        **analyse(samples, marks.get("run0"), marks.get("end")),
        "cycles": run.get("cycles"),
        "faults": run.get("faults"),
        "samples": len(samples),
        "returncode": proc.returncode,
        "rig": args.rig + (" (relaxed safety)" if args.relaxed_safety else ""),
    }
    if marks.get("run0") is None:
        out["error"] = "the trajectory never started (no 'pretension reached' in the log)"
    print(
        "soak: growth after the first minute (MB): "
        + ", ".join(
            f"{k} {v:+.2f} (max {out['rss_max_growth_mb'].get(k, 0):+.2f})" for k, v in out["rss_growth_mb"].items()
        ),
        file=sys.stderr,
        flush=True,
    )
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out, indent=1))
    return 0 if proc.returncode == 0 and marks.get("run0") is not None else 1


if __name__ == "__main__":
    sys.exit(main())
