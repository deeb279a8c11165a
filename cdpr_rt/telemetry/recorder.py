"""MCAP recordings of a rig's telemetry: ``cdpr-rt record`` writes them, ``cdpr-rt plot`` draws them.

A recording has one JSON channel per key (``cdpr/<rig>/state``, ``stats``, ``events``), each with a JSON schema
(Foxglove plots these directly), and the telemetry schema of the state records as metadata.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from cdpr_rt.sim.plots import make_figures

from .attach import install_stop, open_receiver, restore, user_error
from .decode import record_to_dict

STATE_SCHEMA_NAME = "cdpr_rt.State"
MCAP_PROFILE = ""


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
        obj_schema = self.w.register_schema(
            name="cdpr_rt.Json", encoding="jsonschema", data=json.dumps({"type": "object"}).encode()
        )
        for leaf in ("stats", "events"):
            self._channels[leaf] = self.w.register_channel(
                topic=f"cdpr/{rig}/{leaf}", message_encoding="json", schema_id=obj_schema
            )

    def set_schema(self, schema):
        if schema.id in self.schema_ids:
            return
        self.schema_ids.append(schema.id)
        sid = self.w.register_schema(
            name=STATE_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(state_json_schema(schema)).encode()
        )
        self._channels["state"] = self.w.register_channel(
            topic=f"cdpr/{self.rig}/state",
            message_encoding="json",
            schema_id=sid,
            metadata={"cdpr_rt.schema_id": str(schema.id)},
        )
        self.w.add_metadata(f"cdpr_rt.telemetry_schema.{schema.id}", {"schema": json.dumps(schema.doc)})

    def write_state(self, schema, seq, rec, ns):
        d = record_to_dict(rec, schema, seq)
        d["e_norm"] = float(np.linalg.norm(rec["e"]))
        self.w.add_message(
            self._channels["state"],
            log_time=ns,
            publish_time=ns,
            data=json.dumps(d).encode(),
            sequence=seq & 0xFFFFFFFF,
        )
        self.count["state"] += 1
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq

    def write_json(self, leaf, obj, ns):
        self.w.add_message(
            self._channels[leaf],
            log_time=ns,
            publish_time=ns,
            data=json.dumps(obj).encode(),
            sequence=self.count[leaf] & 0xFFFFFFFF,
        )
        self.count[leaf] += 1

    def close(self, summary: dict):
        self.w.add_metadata("cdpr_rt.recording", {k: json.dumps(v) for k, v in summary.items()})
        self.w.finish()
        self._fh.close()


def record_main(args) -> int:
    """``cdpr-rt record``: the rig's telemetry into ``args.out`` (MCAP) until the duration, the end of the
    run (``--until-end``) or a signal; prints the summary as one JSON line; the exit code."""
    out = args.out
    if out.suffix != ".mcap":
        return user_error(f"--out {out}: expected a .mcap file name")
    if not out.parent.exists():
        return user_error(f"--out {out}: directory {out.parent} does not exist")
    stop = threading.Event()
    old = install_stop(stop)
    started = time.monotonic()
    deadline = started + args.duration if args.duration else None
    rx = open_receiver(args, wait=args.wait)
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
        summary = {
            "file": str(out),
            "rig": rx.rig,
            "samples": rec.count["state"],
            "stats": rec.count["stats"],
            "events": rec.count["events"],
            "first_seq": rec.first_seq,
            "last_seq": rec.last_seq,
            "gaps": rx.decoder.gaps,
            "malformed": rx.counters.malformed,
            "counters": dict(rx.counters),
            "end": end_info,
        }
        rx.close()
        rec.close(summary)
        restore(old)
    print(json.dumps(summary), flush=True)
    return 0


# ---- plot ------------------------------------------------------------------------------------------------
def load_series(path: Path) -> dict:
    """State samples of a recording as numpy arrays: t, q, q_des, e_norm, tau_meas, tau_des, theta_hat,
    delta_hat (plus seq, state, tau_m, cycle_us)."""
    cols = {
        k: []
        for k in (
            "seq",
            "t",
            "q",
            "q_des",
            "e_norm",
            "tau_meas",
            "tau_des",
            "tau_m",
            "theta_hat",
            "delta_hat",
            "state",
            "cycle_us",
        )
    }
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


def plot_main(args) -> int:
    """``cdpr-rt plot``: the figures of a recording into ``args.out``, one path a line; the exit code."""
    if not args.file.is_file():
        return user_error(f"{args.file}: no such recording")
    try:
        series = load_series(args.file)
    except Exception as exc:  # noqa: BLE001 - a corrupt file is a user error here
        return user_error(f"{args.file}: not a readable MCAP recording ({type(exc).__name__}: {exc})")
    if len(series["t"]) == 0:
        return user_error(f"{args.file}: no state samples in the recording")
    if args.out.exists() and not args.out.is_dir():
        return user_error(f"--out {args.out}: exists and is not a directory")
    args.out.mkdir(parents=True, exist_ok=True)
    files = make_figures(series, args.out)
    for f in files or []:
        print(f)
    return 0
