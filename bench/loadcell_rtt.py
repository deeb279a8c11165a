"""SYNC -> load-cell answer round trip through the real-time stand-ins (sim_bus hub + simulated robot), as the
controller's cycle sees it, against a trivial echo node on the same hub (the hub and bus time alone).

    python bench/loadcell_rtt.py [--cycles 3000] [--standin-sched nice|fifo|mixed|none] [--json]

The controller's `[safety] sensor_wait` (fraction of the period) has to cover this round trip: at 1 Mbit/s the
SYNC (47 bits) and one 8-byte load-cell frame (~130 bits) are ~180 us of bus time; the rest is the hops through
the Python processes. Prints median, p90, p99 and the share of SYNCs unanswered within 0.5 T and 0.6 T.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time

import can
import numpy as np
from rigkit import DEFAULT_RIG, ROOT, SimRig, pin_standin, stop_process

from cdpr_rt.config import load_rig
from cdpr_rt.system.rtsched import set_timer_slack
from sim_bus.hub import start_hub_process

ECHO = r"""
import os, select, sys
import can
from cdpr_rt.system.rtsched import set_timer_slack
set_timer_slack(1)
bus = can.Bus(interface="sim_bus", channel="sensors", socket_path=sys.argv[1], bitrate=1000000)
reply = can.Message(arbitration_id=0x300, is_extended_id=False, data=bytes(8))
print("ready", flush=True)
while True:
    select.select([bus.fileno()], [], [], 1.0)
    m = bus.recv(0)
    while m is not None:
        if m.arbitration_id == 0x80:
            bus.send(reply, 0.0)
        elif m.arbitration_id == 0x7FF:
            sys.exit(0)
        m = bus.recv(0)
"""


def measure(bus, cycles: int, T: float = 1e-3):
    sync = can.Message(arbitration_id=0x80, is_extended_id=False, data=b"")
    rtt, unanswered = [], 0
    nxt = time.monotonic() + 0.01
    for _ in range(cycles):
        while time.monotonic() < nxt:
            pass
        nxt += T
        while bus.recv(0) is not None:  # answers that came after the previous cycle gave up
            pass
        t0 = time.perf_counter()
        bus.send(sync, 0.0)
        m = bus.recv(0.9 * T)
        if m is None:
            unanswered += 1
        else:
            rtt.append((time.perf_counter() - t0) * 1e6)
    r = np.array(rtt) if rtt else np.array([np.inf])
    pc = np.percentile(r, [50, 90, 99])
    return {
        "median_us": round(float(pc[0]), 1),
        "p90_us": round(float(pc[1]), 1),
        "p99_us": round(float(pc[2]), 1),
        "late_0.5T": round(float((np.sum(r > 0.5 * T * 1e6) + unanswered) / cycles), 4),
        "late_0.6T": round(float((np.sum(r > 0.6 * T * 1e6) + unanswered) / cycles), 4),
        "unanswered": unanswered,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(DEFAULT_RIG))
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--standin-sched", choices=("mixed", "nice", "fifo", "none"), default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cycles < 10:
        ap.error("--cycles must be >= 10")
    out = {}
    rig = load_rig(args.rig)
    # 1. the simulated robot's load cells
    sim = SimRig(args.rig, rig, lockstep=False, ideal=False, standin_sched=args.standin_sched)
    vis = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vis.bind(("127.0.0.1", 0))
    bus = None
    try:
        sim.start_hub()
        sim.start_robot(vis.getsockname()[1])
        sim.wait_ready()
        sim.pin_controller()
        set_timer_slack(1)
        bus = can.Bus(interface="sim_bus", channel=rig.raw["can"]["loadcells"]["bus"], socket_path=sim.socket)
        out["sim_robot"] = measure(bus, args.cycles)
    finally:
        if bus is not None:
            bus.shutdown()
        sim.stop()
        vis.close()
    # 2. a trivial echo node on a hub of its own
    d = tempfile.mkdtemp(prefix="cdpr-rtt-")
    sock = os.path.join(d, "hub.sock")
    hub = start_hub_process(sock, ["sensors:1000000"], mode="realtime")
    echo = None
    bus = None
    try:
        pin_standin(sim, hub.pid)
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        echo = subprocess.Popen([sys.executable, "-c", ECHO, sock], stdout=subprocess.PIPE, text=True, env=env)
        echo.stdout.readline()
        pin_standin(sim, echo.pid)
        bus = can.Bus(interface="sim_bus", channel="sensors", socket_path=sock, bitrate=1000000)
        out["echo"] = measure(bus, args.cycles)
        bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""))
    finally:
        if bus is not None:
            bus.shutdown()
        for p in (echo, hub):
            stop_process(p, timeout=5)
    out["standin_sched"] = args.standin_sched or SimRig.STANDIN_SCHED
    for k in ("sim_robot", "echo"):
        r = out[k]
        print(
            f"{k:10s} SYNC -> answer median/p90/p99 {r['median_us']}/{r['p90_us']}/{r['p99_us']} us, "
            f"later than 0.5 T: {r['late_0.5T'] * 100:.1f} %, than 0.6 T: {r['late_0.6T'] * 100:.1f} %",
            flush=True,
        )
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
