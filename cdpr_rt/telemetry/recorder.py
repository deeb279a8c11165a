"""MCAP recordings of a rig's telemetry: ``cdpr-rt record`` writes them, ``cdpr-rt plot`` draws them.

A recording has one JSON channel per key (``cdpr/<rig>/state``, ``stats``, ``events``), each with a JSON schema
whose every field has one plain type (``number``, ``integer``, ``string``, ``boolean``, ``array`` of one item
type, ``object`` with its ``properties``), so Foxglove opens and plots them; the telemetry schema of the state
records is kept as metadata. With the rig's geometry (:func:`scene_for`) the recording also has the 3D scene
(``cdpr/<rig>/scene``, ``foxglove.SceneUpdate``) and the end-effector's pose (``cdpr/<rig>/tf``,
``foxglove.FrameTransform``), see scene.py. docs/telemetry.md lists the channels and their fields.

Values JSON cannot carry: a non-finite scalar (NaN, inf) is left out of the message, and so is a vector with any
non-finite element; the names of the fields left out are listed in the message's ``missing`` (strings).
``cdpr-rt plot`` reads a field that is left out as NaN. A stats or events field the schema does not declare (an
event pushed with a field of its own) or whose value does not have the declared type goes into ``extra``, a JSON
string of those fields by name (dotted for nested ones).

Times: every message's ``log_time`` and ``publish_time`` are the loop's own sample time ``t`` (seconds) mapped to
nanoseconds on one fixed epoch offset, taken once per recording from the first message that carries a ``t``
(offset = receive wall time - t). State samples, stats (the ``t`` of the window's last sample) and the events that
carry a ``t`` use it; events without one use their ``wall_time``. Log times strictly increase within a channel: a
message whose mapped time is not after the channel's previous one (two samples sharing a ``t``) is logged 1 ns
after it.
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

from cdpr_rt.config import load_rig
from cdpr_rt.errors import ConfigError
from cdpr_rt.sim.plots import make_figures

from .attach import install_stop, open_receiver, restore, user_error
from .decode import record_to_dict
from .json_schemas import EVENTS_SCHEMA, STATE_SCHEMA_NAME, STATS_SCHEMA, conform, state_json_schema
from .scene import FRAME_TRANSFORM_SCHEMA, SCENE_UPDATE_SCHEMA, SceneBuilder

MCAP_PROFILE = ""
NS = 1_000_000_000


def _json(obj) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _text(v):
    """A value for ``extra``: JSON-able, non-finite floats as null (``extra`` is a string, not a typed field)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [_text(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _text(x) for k, x in v.items()}
    return v if v is None or isinstance(v, (int, str, bool)) else str(v)


class LogClock:
    """Log times (ns) from the loop's sample time ``t`` on one epoch offset, strictly increasing per channel.

    The offset (receive wall time - t) is taken from the first message that carries a ``t`` and kept for the
    whole recording. A time not after the channel's previous one becomes that one + 1 ns.
    """

    def __init__(self):
        self.offset_ns: int | None = None
        self._last: dict[str, int] = {}
        self.bumped = 0  # times moved forward to keep a channel strictly increasing

    def mapped(self, t, recv_ns: int) -> int | None:
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            return None
        t_ns = round(t * NS)
        if self.offset_ns is None:
            self.offset_ns = int(recv_ns) - t_ns
        return self.offset_ns + t_ns

    def stamp(self, channel: str, ns: int) -> int:
        last = self._last.get(channel)
        if last is not None and ns <= last:
            ns = last + 1
            self.bumped += 1
        self._last[channel] = ns
        return ns


class ChannelWriter:
    """The state, stats and events channels (JSON, JSON-schema schemas), and the scene and tf channels with a
    scene builder, written to ``writer``: an MCAP ``Writer`` (:class:`McapRecorder`) or anything with its
    ``register_schema`` / ``register_channel`` / ``add_message`` / ``add_metadata`` (the live view's server,
    foxglove_ws.py). The telemetry schema goes in as metadata."""

    def __init__(self, writer, rig: str, scene: SceneBuilder | None = None):
        self.w = writer
        self.rig = rig
        self._channels = {}
        self.count = {"state": 0, "stats": 0, "events": 0, "scene": 0, "tf": 0}
        self.scene = scene
        self.scene_skipped = 0  # scene samples without a finite pose
        self.first_seq = None
        self.last_seq = None
        self.schema_ids = []
        self.clock = LogClock()
        self.left_out = 0  # fields left out of messages (non-finite or not of their type)
        self._schemas = {"stats": STATS_SCHEMA, "events": EVENTS_SCHEMA}
        if scene is not None:
            self._schemas.update(scene=SCENE_UPDATE_SCHEMA, tf=FRAME_TRANSFORM_SCHEMA)
        for leaf, sch in self._schemas.items():
            sid = self.w.register_schema(name=sch["title"], encoding="jsonschema", data=_json(sch))
            self._channels[leaf] = self.w.register_channel(
                topic=f"cdpr/{rig}/{leaf}", message_encoding="json", schema_id=sid
            )

    def set_schema(self, schema):
        if schema.id in self.schema_ids:
            return
        self.schema_ids.append(schema.id)
        sch = state_json_schema(schema)
        self._schemas["state"] = sch
        sid = self.w.register_schema(name=STATE_SCHEMA_NAME, encoding="jsonschema", data=_json(sch))
        self._channels["state"] = self.w.register_channel(
            topic=f"cdpr/{self.rig}/state",
            message_encoding="json",
            schema_id=sid,
            metadata={"cdpr_rt.schema_id": str(schema.id)},
        )
        self.w.add_metadata(f"cdpr_rt.telemetry_schema.{schema.id}", {"schema": json.dumps(schema.doc)})

    def _add(self, leaf, obj, ns, sequence):
        msg, missing, extra = conform(obj, self._schemas[leaf])
        if missing:
            msg["missing"] = missing
            self.left_out += len(missing)
        if extra:
            msg["extra"] = json.dumps(_text(extra), allow_nan=False)
        ns = self.clock.stamp(leaf, ns)
        self._put(leaf, msg, ns, sequence)
        return ns

    def _put(self, leaf, msg, ns, sequence):
        self.w.add_message(
            self._channels[leaf],
            log_time=ns,
            publish_time=ns,
            data=msg if isinstance(msg, bytes) else _json(msg),
            sequence=sequence & 0xFFFFFFFF,
        )
        self.count[leaf] += 1

    def write_state(self, schema, seq, rec, recv_ns):
        d = record_to_dict(rec, schema, seq)
        d["e_norm"] = float(np.linalg.norm(rec["e"]))
        ns = self.clock.mapped(d.get("t"), recv_ns)
        ns = self._add("state", d, recv_ns if ns is None else ns, seq)
        if self.scene is not None and self.scene.due(d.get("t")):
            # built to their schemas (scene.py) from finite values: written as they are, at the sample's time
            try:
                sc = self.scene.scene(d, ns)
                tf = None if sc is None else self.scene.transform(d, ns)
                data = None if sc is None else (_json(sc), _json(tf))
            except (ValueError, TypeError):  # a value JSON cannot carry: no scene for this sample
                data = None
            if data is None:
                self.scene_skipped += 1
            else:
                for leaf, raw in zip(("scene", "tf"), data):
                    self._put(leaf, raw, self.clock.stamp(leaf, ns), self.count[leaf])
        if self.first_seq is None:
            self.first_seq = seq
        self.last_seq = seq

    def write_json(self, leaf, obj, recv_ns):
        ns = self.clock.mapped(obj.get("t"), recv_ns)
        if ns is None:
            wall = obj.get("wall_time")
            ok = isinstance(wall, (int, float)) and not isinstance(wall, bool) and math.isfinite(wall)
            ns = round(wall * NS) if ok else recv_ns
        self._add(leaf, obj, ns, self.count[leaf])

    def write_item(self, rx, item) -> None:
        """Write one item of ``rx.poll()`` (state samples, a schema, stats or an event)."""
        kind = item[0]
        if kind == "state":
            _, seq, recs, ns = item
            schema = rx.decoder.schema
            self.set_schema(schema)
            for i in range(len(recs)):
                self.write_state(schema, seq + i, recs[i], ns)
        elif kind == "schema":
            self.set_schema(item[1])
        else:
            self.write_json(kind, item[1], item[2])


class McapRecorder(ChannelWriter):
    """A :class:`ChannelWriter` into an MCAP file; :meth:`close` adds the summary as metadata."""

    def __init__(self, path: Path, rig: str, scene: SceneBuilder | None = None):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        w = Writer(self._fh)
        w.start(profile=MCAP_PROFILE, library="cdpr-rt")
        super().__init__(w, rig, scene)

    def close(self, summary: dict):
        self.w.add_metadata("cdpr_rt.recording", {k: json.dumps(v) for k, v in summary.items()})
        self.w.finish()
        self._fh.close()


def scene_for(args, rx) -> tuple[SceneBuilder | None, str]:
    """The scene builder of the recorded rig and what it was built from (or why there is none).

    The telemetry does not publish the rig's geometry; the status names the rig file the controller loaded
    (``config.source``), which is read when it is reachable from here; ``--rig-file`` names another copy.
    """
    hz = getattr(args, "scene_hz", 20.0)
    if not hz:
        return None, "off (--scene-hz 0)"
    path = getattr(args, "rig_file", None)
    if path is None:
        try:
            st = rx.status() or {}
        except Exception as exc:  # noqa: BLE001 - zenoh errors: record without a scene
            return None, f"no status ({type(exc).__name__}: {exc})"
        cfg = st.get("config") if isinstance(st.get("config"), dict) else {}
        src = cfg.get("source")
        if not isinstance(src, str) or not Path(src).is_file():
            return None, f"the rig file the status names ({src!r}) is not readable here; give --rig-file"
        path = Path(src)
    try:
        rig = load_rig(path)
    except (OSError, ConfigError) as exc:
        return None, f"{path}: {exc}"
    if rig.name != rx.rig:
        return None, f"{path} is rig {rig.name!r}, not the recorded {rx.rig!r}"
    try:
        return SceneBuilder(rig.geometry, rig.tension["t_min"], rig.tension["t_max"], hz), str(path)
    except ValueError as exc:
        return None, str(exc)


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
    scene, scene_from = scene_for(args, rx)
    rec = McapRecorder(out, rx.rig, scene)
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
            rec.write_item(rx, item)
            if item[0] == "events" and args.until_end and item[1].get("kind") == "telemetry_end":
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
            "scene": {"messages": rec.count["scene"], "skipped": rec.scene_skipped, "from": scene_from},
            "left_out": rec.left_out,
            "time_bumped": rec.clock.bumped,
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
    widths = {}  # vector lengths from the state schema (a field left out of a message reads as NaN)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            if not channel.topic.endswith("/state"):
                continue
            if schema is not None and schema.id not in widths:
                props = json.loads(schema.data).get("properties", {})
                widths[schema.id] = {k: p.get("maxItems") for k, p in props.items() if p.get("type") == "array"}
            width = widths.get(schema.id if schema is not None else None, {})
            d = json.loads(message.data)
            for k in cols:
                v = d.get(k)
                if isinstance(v, list):
                    v = [math.nan if x is None else x for x in v]
                elif v is None:
                    v = [math.nan] * width[k] if width.get(k) is not None else math.nan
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
