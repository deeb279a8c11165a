"""``cdpr-rt monitor``: a live text view of a rig's telemetry, or its state samples as JSON lines."""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque

import numpy as np

from .attach import install_stop, open_receiver, restore, user_error
from .decode import record_to_dict


def _e_norm(rec) -> float:
    return float(np.linalg.norm(rec["e"]))


def _fmt_vec(v, fmt="{:8.3f}"):
    return " ".join(fmt.format(float(x)) for x in v)


def render_view(rx, last, stats, events, started) -> str:
    c = rx.counters
    dec = rx.decoder
    lines = [f"cdpr-rt monitor  rig={rx.rig}  {time.strftime('%H:%M:%S')}  up {time.monotonic() - started:6.1f}s"]
    if last is None:
        lines.append("waiting for state samples..." + ("" if dec.schema else " (no schema yet)"))
    else:
        seq, rec = last
        name = dec.schema.state_name(rec["state"]) if dec.schema else str(int(rec["state"]))
        lines += [
            f"state {name:<11s} t={float(rec['t']):10.3f} s  cycle={int(rec['cycle'])}  seq={seq}",
            f"|e|      {_e_norm(rec):12.6f}   e = [{_fmt_vec(rec['e'], '{:9.5f}')}]",
            f"q        [{_fmt_vec(rec['q'])}]",
            f"q_des    [{_fmt_vec(rec['q_des'])}]",
            f"tau_des  [{_fmt_vec(rec['tau_des'], '{:8.2f}')}] N",
            f"tau_meas [{_fmt_vec(rec['tau_meas'], '{:8.2f}')}] N",
            f"tau_m    [{_fmt_vec(rec['tau_m'], '{:8.3f}')}] N m",
            f"loop     cycle {float(rec['cycle_us']):7.1f} us  late {float(rec['wake_late_us']):7.1f} us  "
            f"overruns {int(rec['overruns'])}  misses {int(rec['misses'])}  faults {int(rec['faults'])}",
        ]
    if stats:
        tel = stats.get("telemetry", {})
        lines.append(
            f"stats    cycle mean {stats.get('cycle_us_mean')} max {stats.get('cycle_us_max')} us;  "
            f"sent {tel.get('sent')} dropped {tel.get('dropped')} decimated {tel.get('decimated')}"
        )
    lines.append(
        f"rx       samples {dec.received}  gaps {dec.gaps}  malformed {c.malformed}"
        + (
            f" ({', '.join(f'{k[10:]}={v}' for k, v in sorted(c.items()) if k.startswith('malformed.'))})"
            if c.malformed
            else ""
        )
    )
    lines.append("events:")
    for ev in list(events)[-6:]:
        lines.append(f"  [{ev.get('kind')}] {ev.get('message', '')}")
    return "\n".join(lines)


def monitor_main(args) -> int:
    """``cdpr-rt monitor``: a live view of the rig's state, or JSON lines (``--json``); the exit code."""
    if args.count is not None and not args.json:
        return user_error("--count needs --json")

    stop = threading.Event()
    old = install_stop(stop)
    started = time.monotonic()
    deadline = started + args.timeout if args.timeout else None
    rx = open_receiver(args, wait=args.timeout or 5.0)
    printed = 0
    last = None
    stats = None
    events = deque(maxlen=20)
    tty = sys.stdout.isatty()
    next_draw = 0.0
    rc = 0
    try:
        while not stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                rc = 1 if args.json and args.count else 0
                break
            item = rx.poll(0.05)
            if item is not None:
                kind = item[0]
                if kind == "state":
                    _, seq, recs, _ns = item
                    for i in range(len(recs)):
                        last = (seq + i, recs[i])
                        if args.json:
                            d = record_to_dict(recs[i], rx.decoder.schema, seq + i)
                            d["e_norm"] = _e_norm(recs[i])
                            d["rx_malformed"] = rx.counters.malformed
                            print(json.dumps(d), flush=True)
                            printed += 1
                            if args.count and printed >= args.count:
                                stop.set()
                                break
                elif kind == "stats":
                    stats = item[1]
                elif kind == "events":
                    events.append(item[1])
            if not args.json and time.monotonic() >= next_draw:
                next_draw = time.monotonic() + args.refresh
                view = render_view(rx, last, stats, events, started)
                sys.stdout.write(("\x1b[H\x1b[2J" if tty else "\n") + view + "\n")
                sys.stdout.flush()
    except BrokenPipeError:
        pass
    finally:
        summary = {
            "received": rx.decoder.received,
            "gaps": rx.decoder.gaps,
            "malformed": rx.counters.malformed,
            "counters": dict(rx.counters),
        }
        rx.close()
        restore(old)
        print(json.dumps({"monitor_summary": summary}), file=sys.stderr)
    return rc
