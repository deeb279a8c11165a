"""Cost of the loop's telemetry hand-off: ring push (claim + fill + commit) per cycle, in microseconds,
with the telemetry thread off and on (publishing to a subscriber over loopback Zenoh), in one run.

    .venv/bin/python bench/telemetry.py [--cycles 3000] [--json]

"off": the ring is drained inline by the fake loop after the timed region (no other Python thread).
"on 100 Hz" / "on 1 kHz": a TelemetryThread drains and publishes (state_hz = 100 / 0 = every sample) and an
in-process subscriber decodes everything. The loop sleeps to absolute 1 ms deadlines as the real loop does.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np
from rigkit import free_port

from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype
from cdpr_rt.telemetry.publisher import TelemetryThread
from cdpr_rt.telemetry.receiver import Receiver


def loop(ring, cycles, inline_drain, period=1e-3):
    q = np.zeros(3)
    tau = np.zeros(4)
    th = np.zeros(6)
    cost = np.empty(cycles)
    late = np.empty(cycles)
    t0 = time.perf_counter()
    for k in range(cycles):
        deadline = t0 + k * period
        d = deadline - time.perf_counter()
        if d > 0:
            time.sleep(d)
        now = time.perf_counter()
        late[k] = now - deadline
        q[0] = k * 1e-3
        a = time.perf_counter()
        rec = ring.push()
        rec["t"] = k * period
        rec["cycle"] = k
        rec["state"] = 3
        rec["q"] = q
        rec["qdot"] = q
        rec["q_des"] = q
        rec["e"] = q
        rec["tau_des"] = tau
        rec["tau_meas"] = tau
        rec["tau_m"] = tau
        rec["omega"] = tau
        rec["theta_hat"] = th
        rec["delta_hat"] = 0.0
        rec["cycle_us"] = 100.0
        rec["wake_late_us"] = late[k] * 1e6
        ring.commit()
        cost[k] = time.perf_counter() - a
        if inline_drain:
            ring.pop_batch()
    return cost * 1e6, late * 1e6


def summary(x):
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def run(cycles):
    dt = make_sample_dtype(3, 4, 6)
    results = {}
    ring = LocalRing(dt, 4096)
    cost, late = loop(ring, cycles, inline_drain=True)
    results["off"] = {"push_us": summary(cost), "wake_late_us": summary(late), "ring_dropped": ring.dropped}
    for label, hz in (("on 100 Hz", 100.0), ("on 1 kHz", 0.0)):
        ring = LocalRing(dt, 4096)
        port = free_port()
        tt = TelemetryThread(ring, "bench", {"listen": [f"tcp/127.0.0.1:{port}"]}, {"state_hz": hz})
        tt.start()
        rx = Receiver([f"tcp/127.0.0.1:{port}"], "bench")
        stop = threading.Event()
        try:
            rx.subscribe()
            tt.wait_for_subscribers(10)

            def consume():
                while not stop.is_set():
                    rx.poll(0.05)

            c = threading.Thread(target=consume, daemon=True)
            c.start()
            cost, late = loop(ring, cycles, inline_drain=False)
        finally:
            tt.stop()
            stop.set()
            rx.close()
        results[label] = {
            "push_us": summary(cost),
            "wake_late_us": summary(late),
            "ring_dropped": ring.dropped,
            "sent": tt.sent,
            "received": rx.decoder.received,
            "rx_gaps": rx.decoder.gaps,
        }
    return results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.cycles < 100:
        ap.error("--cycles must be >= 100")
    res = run(args.cycles)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(
        f"ring push + fill + commit per cycle, {args.cycles} cycles at 1 kHz (us); "
        f"switchinterval {sys.getswitchinterval() * 1e3:.1f} ms"
    )
    print(f"{'':12s} {'median':>8s} {'p99':>8s} {'max':>9s}   {'late p99':>9s} {'late max':>9s}   extra")
    for k, v in res.items():
        p, lt = v["push_us"], v["wake_late_us"]
        extra = {kk: vv for kk, vv in v.items() if kk not in ("push_us", "wake_late_us")}
        print(
            f"{k:12s} {p['median']:8.2f} {p['p99']:8.2f} {p['max']:9.1f}   {lt['p99']:9.1f} {lt['max']:9.1f}   {extra}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
