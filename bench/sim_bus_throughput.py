"""sim_bus benchmark: frames/s and one-way latency between two processes through the hub (realtime mode).

    .venv/bin/python bench/sim_bus_throughput.py [--frames 30000] [--bitrate 1000000] [--rate 2000]

Three measurements, each with a fresh hub process, one sender process and one receiver process:
  1. capacity: the sender sends as fast as it can on a channel with a very high virtual bitrate (so the hub's CPU,
     not the bus, is the limit); frames/s = frames received / (last receive - first send).
  2. saturated bus: the same at --bitrate (default 1 Mbit/s): the bus limits the rate to about bitrate / bits per
     frame.
  2b. --pairs N (default 3) saturated buses at once, one sender/receiver pair each: total frames/s.
  3. latency: the sender sends --rate frames/s (in bursts of --burst per tick) at --bitrate, each carrying its
     CLOCK_MONOTONIC send time; the receiver reports one-way latency (receive time - send time), which includes
     the frame's own time on the bus (about 110-135 us for 8 bytes at 1 Mbit/s).
Prints one line per measurement, and a JSON summary with --json.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import can  # noqa: E402

from sim_bus.control import HubControl  # noqa: E402
from sim_bus.hub import start_hub_process, stop_hub_process  # noqa: E402

STAMP = struct.Struct("<Q")  # send time, ns, CLOCK_MONOTONIC (shared by all processes of the machine)


def role_send(a) -> int:
    bus = can.Bus(interface="sim_bus", channel=a.channel, socket_path=a.socket)
    try:
        msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8))
        period = a.burst / a.rate if a.rate else 0.0
        t0 = time.monotonic()
        k = 0
        sent = 0
        while sent < a.frames:
            if period:
                deadline = t0 + k * period
                k += 1
                dt = deadline - time.monotonic()
                if dt > 0:
                    time.sleep(dt)
            for _ in range(min(a.burst if period else 64, a.frames - sent)):
                msg.data = STAMP.pack(time.monotonic_ns())
                bus.send(msg, timeout=10.0)
                sent += 1
    finally:
        bus.shutdown()
    return 0


def role_recv(a) -> int:
    bus = can.Bus(interface="sim_bus", channel=a.channel, socket_path=a.socket)
    lat = []
    lag = []  # receive time - end of the frame on the hub's bus clock (hub delivery + receiver wake-up)
    n = 0
    t_first_send = None
    t_last = None
    try:
        print("ready", flush=True)
        while n < a.frames:
            m = bus.recv(timeout=10.0)
            if m is None:
                break
            now = time.monotonic_ns()
            lag.append(time.time() - m.timestamp)
            sent_ns = STAMP.unpack_from(m.data)[0]
            if t_first_send is None:
                t_first_send = sent_ns
            lat.append(now - sent_ns)
            t_last = now
            n += 1
    finally:
        bus.shutdown()
    lat.sort()
    lag.sort()
    out = {"received": n, "t_first_send_ns": t_first_send, "t_last_ns": t_last}
    if n:
        out["frames_per_s"] = n / ((t_last - t_first_send) / 1e9) if t_last > t_first_send else None
        out["latency_us"] = {
            "median": lat[n // 2] / 1e3,
            "p99": lat[min(n - 1, int(n * 0.99))] / 1e3,
            "max": lat[-1] / 1e3,
            "min": lat[0] / 1e3,
        }
        out["after_frame_end_us"] = {"median": lag[n // 2] * 1e6, "p99": lag[min(n - 1, int(n * 0.99))] * 1e6}
    print(json.dumps(out), flush=True)
    return 0


def run_pair(sock: str, bitrate: int, frames: int, rate: float, burst: int, pairs: int = 1) -> dict:
    """One hub, ``pairs`` channels, one sender and one receiver process per channel."""
    names = [f"bench{i}" if pairs > 1 else "bench" for i in range(pairs)]
    hub = start_hub_process(sock, [f"{n}:{bitrate}" for n in names])
    procs = []
    try:
        rxs = []
        for n in names:
            common = ["--socket", sock, "--channel", n, "--frames", str(frames)]
            rx = subprocess.Popen(
                [sys.executable, __file__, "--role", "recv"] + common, stdout=subprocess.PIPE, text=True
            )
            procs.append(rx)
            rxs.append(rx)
            assert rx.stdout.readline().strip() == "ready"
        for n in names:
            common = ["--socket", sock, "--channel", n, "--frames", str(frames)]
            procs.append(
                subprocess.Popen(
                    [sys.executable, __file__, "--role", "send", "--rate", str(rate), "--burst", str(burst)] + common
                )
            )
        outs = [json.loads(rx.communicate(timeout=600)[0].strip().splitlines()[-1]) for rx in rxs]
        for p in procs:
            p.wait(timeout=60)
        with HubControl(sock) as ctl:
            st = ctl.stats()
        res = outs[0] if pairs == 1 else {"per_channel": outs}
        if pairs > 1:
            res["received"] = sum(o["received"] for o in outs)
            t0 = min(o["t_first_send_ns"] for o in outs)
            t1 = max(o["t_last_ns"] for o in outs)
            res["frames_per_s"] = res["received"] / ((t1 - t0) / 1e9)
        fr = sum(st[n]["frames"] for n in names)
        res["hub"] = {k: sum(st[n][k] for n in names) for k in ("frames", "bits", "dropped", "rx_overflow")}
        res["bits_per_frame"] = res["hub"]["bits"] / fr if fr else None
        return res
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        stop_hub_process(hub)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--role", choices=("send", "recv"))
    p.add_argument("--socket")
    p.add_argument("--channel", default="bench")
    p.add_argument("--frames", type=int, default=30000)
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--rate", type=float, default=2000.0, help="latency run: frames/s")
    p.add_argument("--burst", type=int, default=1, help="latency run: frames per tick")
    p.add_argument("--pairs", type=int, default=3, help="also saturate this many buses at once (0/1: skip)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.role == "send":
        return role_send(a)
    if a.role == "recv":
        return role_recv(a)

    results = {}
    with tempfile.TemporaryDirectory(prefix="simbus-bench-") as d:
        sock = os.path.join(d, "hub.sock")
        r = run_pair(sock, 1_000_000_000, a.frames, 0, 1)
        results["capacity"] = r
        print(
            f"capacity (1 Gbit/s virtual bus): {r['frames_per_s']:.0f} frames/s, {r['received']}/{a.frames} "
            f"received, hub rx_overflow {r['hub']['rx_overflow']}"
        )
        r = run_pair(sock, a.bitrate, a.frames // 2, 0, 1)
        results["saturated"] = r
        bits = r["bits_per_frame"]
        print(
            f"saturated {a.bitrate} bit/s bus: {r['frames_per_s']:.0f} frames/s "
            f"(bus limit {a.bitrate / bits:.0f} frames/s for the measured {bits:.1f} bits/frame)"
        )
        if a.pairs > 1:
            r = run_pair(sock, a.bitrate, a.frames // 2, 0, 1, a.pairs)
            results["saturated_multi"] = r
            print(
                f"{a.pairs} saturated {a.bitrate} bit/s buses at once: {r['frames_per_s']:.0f} frames/s total, "
                f"{r['received']}/{a.pairs * (a.frames // 2)} received"
            )
        n = max(2000, int(a.rate * 5))
        r = run_pair(sock, a.bitrate, n, a.rate, a.burst)
        results["latency"] = r
        lat = r["latency_us"]
        print(
            f"latency at {a.rate:.0f} frames/s (bursts of {a.burst}) on {a.bitrate} bit/s: median "
            f"{lat['median']:.0f} us, p99 {lat['p99']:.0f} us, max {lat['max']:.0f} us "
            f"(includes the frame's {bits / a.bitrate * 1e6:.0f} us on the bus), {r['received']}/{n} received; "
            f"receive time - frame end on the bus clock: median {r['after_frame_end_us']['median']:.0f} us, "
            f"p99 {r['after_frame_end_us']['p99']:.0f} us"
        )
    if a.json:
        print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
