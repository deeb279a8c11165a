"""Subcommands ``monitor``, ``record``, ``plot`` (telemetry over Zenoh; recordings in MCAP)."""
from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

# MCAP: one JSON channel per key, each with a JSON schema (Foxglove plots these directly).
STATE_SCHEMA_NAME = "cdpr_rt.State"
MCAP_PROFILE = ""


def _err(msg: str) -> int:
    print(f"cdpr-rt: {msg}", file=sys.stderr)
    return 2


def _install_stop(stop: threading.Event):
    def handler(signum, frame):
        stop.set()
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:   # not the main thread
            pass
    return old


def _restore(old):
    for sig, h in old.items():
        signal.signal(sig, h)


def _open_receiver(args, wait: float):
    from .receiver import NoRigError, Receiver
    try:
        rx = Receiver([args.connect], args.rig)
    except Exception as exc:   # noqa: BLE001 - zenoh.ZError and friends
        raise SystemExit(_err(f"cannot open a Zenoh session to {args.connect}: {exc}"))
    try:
        rx.resolve_rig(wait=wait)
        rx.subscribe()
    except NoRigError as exc:
        rx.close()
        print(f"cdpr-rt: {exc}", file=sys.stderr)
        raise SystemExit(1)
    # subscribe() declared the subscribers, then asked for the schema over the same link: the rig has seen the
    # subscriptions by now (tests wait for this line before the run starts, so no sample is missed)
    print(f"cdpr-rt: subscribed to cdpr/{rx.rig}/{{state,stats,events,schema}} via {args.connect}"
          f"{'' if rx.decoder.schema is not None else ' (no schema yet)'}", file=sys.stderr, flush=True)
    return rx


# ---- monitor ---------------------------------------------------------------------------------------------
def _e_norm(rec) -> float:
    import numpy as np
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
        lines.append(f"stats    cycle mean {stats.get('cycle_us_mean')} max {stats.get('cycle_us_max')} us;  "
                     f"sent {tel.get('sent')} dropped {tel.get('dropped')} decimated {tel.get('decimated')}")
    lines.append(f"rx       samples {dec.received}  gaps {dec.gaps}  malformed {c.malformed}"
                 + (f" ({', '.join(f'{k[10:]}={v}' for k, v in sorted(c.items()) if k.startswith('malformed.'))})"
                    if c.malformed else ""))
    lines.append("events:")
    for ev in list(events)[-6:]:
        lines.append(f"  [{ev.get('kind')}] {ev.get('message', '')}")
    return "\n".join(lines)


def cmd_monitor(args) -> int:
    if args.count is not None and not args.json:
        return _err("--count needs --json")
    from .decode import record_to_dict

    stop = threading.Event()
    old = _install_stop(stop)
    started = time.monotonic()
    deadline = started + args.timeout if args.timeout else None
    rx = _open_receiver(args, wait=args.timeout or 5.0)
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
        summary = {"received": rx.decoder.received, "gaps": rx.decoder.gaps, "malformed": rx.counters.malformed,
                   "counters": dict(rx.counters)}
        rx.close()
        _restore(old)
        print(json.dumps({"monitor_summary": summary}), file=sys.stderr)
    return rc


# ---- record ----------------------------------------------------------------------------------------------
def state_json_schema(schema) -> dict:
    """JSON schema of one recorded state message (from the telemetry schema)."""
    props = {"seq": {"type": "integer"}, "state_name": {"type": "string"}, "e_norm": {"type": "number"}}
    for f in schema.doc["record"]["fields"]:
        kind = "number" if f["dtype"][1] == "f" else "integer"
        if f["shape"]:
            props[f["name"]] = {"type": "array", "items": {"type": [kind, "null"]}}
        else:
            props[f["name"]] = {"type": [kind, "null"]}
    return {"title": STATE_SCHEMA_NAME, "type": "object", "properties": props}


class McapRecorder:
    """Writes state (JSON per record), stats and events (JSON) channels; the telemetry schema as metadata."""

    def __init__(self, path: Path, rig: str):
        from mcap.writer import Writer

        self.path = Path(path)
        self.rig = rig
        self._fh = open(self.path, "wb")
        self.w = Writer(self._fh)
        self.w.start(profile=MCAP_PROFILE, library="cdpr-rt")
        self._channels = {}
        self.count = {"state": 0, "stats": 0, "events": 0}
        self.first_seq = None
        self.last_seq = None
        self.schema_ids = []
        obj_schema = self.w.register_schema(name="cdpr_rt.Json", encoding="jsonschema",
                                            data=json.dumps({"type": "object"}).encode())
        for leaf in ("stats", "events"):
            self._channels[leaf] = self.w.register_channel(topic=f"cdpr/{rig}/{leaf}", message_encoding="json",
                                                           schema_id=obj_schema)

    def set_schema(self, schema):
        if schema.id in self.schema_ids:
            return
        self.schema_ids.append(schema.id)
        sid = self.w.register_schema(name=STATE_SCHEMA_NAME, encoding="jsonschema",
                                     data=json.dumps(state_json_schema(schema)).encode())
        self._channels["state"] = self.w.register_channel(
            topic=f"cdpr/{self.rig}/state", message_encoding="json", schema_id=sid,
            metadata={"cdpr_rt.schema_id": str(schema.id)})
        self.w.add_metadata(f"cdpr_rt.telemetry_schema.{schema.id}", {"schema": json.dumps(schema.doc)})

    def write_state(self, schema, seq, rec, ns):
        from .decode import record_to_dict
        import numpy as np

        d = record_to_dict(rec, schema, seq)
        d["e_norm"] = float(np.linalg.norm(rec["e"]))
        self.w.add_message(self._channels["state"], log_time=ns, publish_time=ns,
                           data=json.dumps(d).encode(), sequence=seq & 0xFFFFFFFF)
        self.count["state"] += 1
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq

    def write_json(self, leaf, obj, ns):
        self.w.add_message(self._channels[leaf], log_time=ns, publish_time=ns, data=json.dumps(obj).encode(),
                           sequence=self.count[leaf] & 0xFFFFFFFF)
        self.count[leaf] += 1

    def close(self, summary: dict):
        self.w.add_metadata("cdpr_rt.recording", {k: json.dumps(v) for k, v in summary.items()})
        self.w.finish()
        self._fh.close()


def cmd_record(args) -> int:
    out = args.out
    if out.suffix != ".mcap":
        return _err(f"--out {out}: expected a .mcap file name")
    if not out.parent.exists():
        return _err(f"--out {out}: directory {out.parent} does not exist")
    stop = threading.Event()
    old = _install_stop(stop)
    started = time.monotonic()
    deadline = started + args.duration if args.duration else None
    rx = _open_receiver(args, wait=args.wait)
    rec = McapRecorder(out, rx.rig)
    end_info = None
    end_deadline = None
    try:
        while not stop.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if end_info is not None:
                want = end_info.get("last_seq", -1)
                if (rec.last_seq is not None and rec.last_seq >= want) or want < 0 or now >= end_deadline:
                    break
            if rec._channels.get("state") is None and rx.decoder.schema is not None:
                rec.set_schema(rx.decoder.schema)
            item = rx.poll(0.05)
            if item is None:
                continue
            kind = item[0]
            if kind == "state":
                _, seq, recs, ns = item
                schema = rx.decoder.schema
                rec.set_schema(schema)
                for i in range(len(recs)):
                    rec.write_state(schema, seq + i, recs[i], ns)
            elif kind == "schema":
                rec.set_schema(item[1])
            else:
                rec.write_json(kind, item[1], item[2])
                if kind == "events" and args.until_end and item[1].get("kind") == "telemetry_end":
                    end_info = item[1]
                    end_deadline = time.monotonic() + 3.0
        # take what is already queued
        while rx.pending():
            item = rx.poll(None)
            if item is None:
                continue
            if item[0] == "state":
                rec.set_schema(rx.decoder.schema)
                for i in range(len(item[2])):
                    rec.write_state(rx.decoder.schema, item[1] + i, item[2][i], item[3])
            elif item[0] in ("stats", "events"):
                rec.write_json(item[0], item[1], item[2])
    finally:
        summary = {"file": str(out), "rig": rx.rig, "samples": rec.count["state"], "stats": rec.count["stats"],
                   "events": rec.count["events"], "first_seq": rec.first_seq, "last_seq": rec.last_seq,
                   "gaps": rx.decoder.gaps, "malformed": rx.counters.malformed,
                   "counters": dict(rx.counters), "end": end_info}
        rx.close()
        rec.close(summary)
        _restore(old)
    print(json.dumps(summary), flush=True)
    return 0


# ---- plot ------------------------------------------------------------------------------------------------
def load_series(path: Path) -> dict:
    """State samples of a recording as numpy arrays: t, q, q_des, e_norm, tau_meas, tau_des, theta_hat,
    delta_hat (plus seq, state, tau_m, cycle_us)."""
    import numpy as np
    from mcap.reader import make_reader

    cols = {k: [] for k in ("seq", "t", "q", "q_des", "e_norm", "tau_meas", "tau_des", "tau_m", "theta_hat",
                            "delta_hat", "state", "cycle_us")}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages():
            if not channel.topic.endswith("/state"):
                continue
            d = json.loads(message.data)
            for k in cols:
                v = d.get(k)
                if isinstance(v, list):
                    v = [math.nan if x is None else x for x in v]
                elif v is None:
                    v = math.nan
                cols[k].append(v)
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def fallback_figures(series: dict, out_dir: Path) -> list[Path]:
    """Basic PNGs (used while cdpr_rt.sim.plots.make_figures does not exist)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = series["t"]
    files = []

    def save(fig, name):
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=100)
        plt.close(fig)
        files.append(p)

    q, qd = series["q"], series["q_des"]
    dof = q.shape[1] if q.ndim == 2 else 0
    fig, axs = plt.subplots(max(dof, 1), 1, figsize=(8, 2 * max(dof, 1)), sharex=True, squeeze=False)
    for i in range(dof):
        axs[i, 0].plot(t, q[:, i], label="q")
        axs[i, 0].plot(t, qd[:, i], "--", label="q_des")
        axs[i, 0].set_ylabel(f"q[{i}]")
    axs[0, 0].legend(loc="upper right")
    axs[-1, 0].set_xlabel("t [s]")
    save(fig, "tracking.png")

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t, series["e_norm"])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|e|")
    save(fig, "error_norm.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    td, tm = series["tau_des"], series["tau_meas"]
    for i in range(td.shape[1] if td.ndim == 2 else 0):
        line, = ax.plot(t, tm[:, i], label=f"meas {i}")
        ax.plot(t, td[:, i], "--", color=line.get_color(), label=f"des {i}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tension [N]")
    ax.legend(ncol=4, fontsize="small")
    save(fig, "tensions.png")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    th = series["theta_hat"]
    for i in range(th.shape[1] if th.ndim == 2 else 0):
        a1.plot(t, th[:, i], label=f"theta_hat[{i}]")
    a1.set_ylabel("theta_hat")
    a2.plot(t, series["delta_hat"])
    a2.set_ylabel("delta_hat")
    a2.set_xlabel("t [s]")
    save(fig, "adaptation.png")
    return files


def make_figures(series: dict, out_dir: Path):
    try:
        from cdpr_rt.sim import plots
    except ModuleNotFoundError as exc:
        if exc.name not in ("cdpr_rt.sim.plots", "cdpr_rt.sim"):
            raise
        plots = None
    if plots is not None and hasattr(plots, "make_figures"):
        return plots.make_figures(series, out_dir)
    return fallback_figures(series, out_dir)


def cmd_plot(args) -> int:
    if not args.file.is_file():
        return _err(f"{args.file}: no such recording")
    try:
        series = load_series(args.file)
    except Exception as exc:   # noqa: BLE001 - a corrupt file is a user error here
        return _err(f"{args.file}: not a readable MCAP recording ({type(exc).__name__}: {exc})")
    if len(series["t"]) == 0:
        return _err(f"{args.file}: no state samples in the recording")
    if args.out.exists() and not args.out.is_dir():
        return _err(f"--out {args.out}: exists and is not a directory")
    args.out.mkdir(parents=True, exist_ok=True)
    files = make_figures(series, args.out)
    for f in files or []:
        print(f)
    return 0
