"""Telemetry thread: drains the loop's ring and publishes on Zenoh. The loop never calls Zenoh.

Keys (``<rig>`` = rig name):
    cdpr/<rig>/state    binary: 16-byte header + raw ring records (see schema.py); decimated to ``state_hz``
                        (default 100 Hz, 0 = every sample), consecutive ``seq`` per published record
    cdpr/<rig>/stats    JSON, ~``stats_hz`` (10 Hz): loop timing over the window, counters, telemetry counters
    cdpr/<rig>/events   JSON, one message per event: state changes seen in the samples, events the loop pushed
                        into :class:`EventQueue` (faults with reasons), telemetry_start / telemetry_end
    cdpr/<rig>/schema   JSON schema document, published once at start and answered by a queryable
    cdpr/<rig>/status   queryable: JSON current status + config

All publishers use congestion control DROP: if Zenoh cannot keep up it drops rather than blocks. Samples that do
not fit in the ring are dropped by the producer (``ring.dropped``). Zenoh-internal drops are invisible to the
sender; receivers see them as gaps in ``seq``.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time

import numpy as np
import zenoh

from . import schema as wire
from .command import CommandChannel
from .zenoh_session import session_from

DEFAULT_RATES = {"state_hz": 100.0, "stats_hz": 10.0}


class EventQueue:
    """Non-blocking event mailbox for the loop: ``events.push("fault", "tension 3 above t_max", cable=3)``.

    A bounded deque: when the consumer falls behind the oldest events are dropped and counted.
    """

    def __init__(self, maxlen: int = 256):
        self._q = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.pushed = 0  # producer-owned
        self.popped = 0  # consumer-owned

    def push(self, kind: str, message: str = "", **fields) -> None:
        self._q.append((time.time(), kind, message, fields))
        self.pushed += 1

    append = push

    def pop_all(self):
        out = []
        while True:
            try:
                out.append(self._q.popleft())
            except IndexError:
                break
        self.popped += len(out)
        return out

    @property
    def dropped(self) -> int:
        return max(0, self.pushed - self.popped - len(self._q))


def _matching(pub) -> bool:
    # zenoh-python 1.x returns a MatchingStatus object (always truthy) despite the stub saying bool
    ms = pub.matching_status
    return bool(getattr(ms, "matching", ms))


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


class TelemetryThread(threading.Thread):
    """Publish the ring's samples; see the module docstring for keys.

    ``session_cfg``: a ``zenoh.Config``, a dict of :func:`make_config` kwargs (``listen``, ``connect``, ``mode``),
    or None (listen on tcp/127.0.0.1:7447). ``rates``: ``{"state_hz": 100, "stats_hz": 10}``.
    ``events``: an :class:`EventQueue` the loop pushes to (one is created if None). ``config``: JSON-able dict
    answered by the status queryable. ``commands``: a :class:`CommandChannel` declared on this session if enabled.
    """

    def __init__(
        self,
        ring,
        rig_name: str,
        session_cfg=None,
        rates: dict | None = None,
        *,
        events: EventQueue | None = None,
        config: dict | None = None,
        state_names=wire.DEFAULT_STATE_NAMES,
        commands: CommandChannel | None = None,
        batch: int = 256,
        idle_sleep: float = 0.002,
        session=None,
    ):
        super().__init__(name=f"telemetry-{rig_name}", daemon=True)
        self.ring = ring
        self.rig = wire.validate_rig_name(rig_name)
        self.session_cfg = session_cfg
        r = dict(DEFAULT_RATES)
        if rates:
            unknown = set(rates) - set(DEFAULT_RATES)
            if unknown:
                raise ValueError(f"unknown telemetry rates {sorted(unknown)}; known: {sorted(DEFAULT_RATES)}")
            r.update(rates)
        for k, v in r.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"telemetry rate {k} must be a number >= 0, got {v!r}")
        if r["stats_hz"] == 0:
            raise ValueError("stats_hz must be > 0")
        self.rates = r
        self.events = events if events is not None else EventQueue()
        self.config = config or {}
        self.commands = commands if commands is not None else CommandChannel(enabled=False)
        self.schema = wire.build_schema(ring.dtype, self.rig, state_names)
        self.schema_json = json.dumps(self.schema)
        self.schema_id = self.schema["schema_id"]
        self.state_names = list(state_names)
        self._batch_buf = np.empty(batch, dtype=ring.dtype)
        self._idle_sleep = idle_sleep
        self._stop_evt = threading.Event()
        self._session = session
        self._own_session = session is None
        self._opened = False
        # counters (written by this thread only)
        self.seq = 0  # next state seq
        self.sent = 0  # state records handed to zenoh
        self.put_errors = 0  # put() raised (counted as dropped)
        self.decimated = 0  # skipped by the state rate
        self.drained = 0  # records taken from the ring
        self.events_sent = 0
        self.stats_sent = 0
        self.error: BaseException | None = None
        self._next_state_t = -math.inf
        self._last_state = None
        self._last_rec = None
        self._win = self._new_window()
        self._status = {}
        self._t_start = time.monotonic()

    # ---- lifecycle -----------------------------------------------------------------------------------------
    def open(self):
        """Open the session and declare everything (called by start(); errors raise to the caller)."""
        if self._opened:
            return
        if self._session is None:
            self._session = session_from(self.session_cfg)
        s = self._session
        drop = zenoh.CongestionControl.DROP
        try:
            self._pub_state = s.declare_publisher(
                wire.key(self.rig, "state"), congestion_control=drop, encoding="application/octet-stream"
            )
            self._pub_stats = s.declare_publisher(
                wire.key(self.rig, "stats"), congestion_control=drop, encoding="application/json"
            )
            self._pub_events = s.declare_publisher(
                wire.key(self.rig, "events"), congestion_control=drop, encoding="application/json"
            )
            self._pub_schema = s.declare_publisher(
                wire.key(self.rig, "schema"), congestion_control=drop, encoding="application/json"
            )
            self._q_schema = s.declare_queryable(wire.key(self.rig, "schema"), self._on_schema_query)
            self._q_status = s.declare_queryable(wire.key(self.rig, "status"), self._on_status_query)
            self.commands.declare(s, self.rig)
        except BaseException:
            self._close_session()
            raise
        self._opened = True
        self._update_status()

    def start(self):
        self.open()
        super().start()

    def stop(self, timeout: float = 5.0):
        """Drain what is left in the ring, publish telemetry_end, close the session."""
        self._stop_evt.set()
        if self.is_alive():
            self.join(timeout)
        self._close_session()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    def _close_session(self):
        self.commands.undeclare()
        if self._session is not None and self._own_session:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass
        self._session = None

    def wait_for_subscribers(self, timeout: float = 10.0, key: str = "state") -> bool:
        """Block (the caller, not the loop) until a subscriber matches ``cdpr/<rig>/<key>``."""
        pub = {"state": self._pub_state, "stats": self._pub_stats, "events": self._pub_events}[key]
        end = time.monotonic() + timeout
        while True:
            if _matching(pub):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)

    # ---- counters ------------------------------------------------------------------------------------------
    @property
    def dropped(self) -> int:
        """Samples lost on the sender side: ring overflow + failed puts."""
        return self.ring.dropped + self.put_errors

    def counters(self) -> dict:
        return {
            "seq": self.seq,
            "sent": self.sent,
            "dropped": self.dropped,
            "ring_dropped": self.ring.dropped,
            "put_errors": self.put_errors,
            "decimated": self.decimated,
            "drained": self.drained,
            "ring_pushed": self.ring.pushed,
            "ring_queued": len(self.ring),
            "events_sent": self.events_sent,
            "events_dropped": self.events.dropped,
            "stats_sent": self.stats_sent,
        }

    # ---- thread --------------------------------------------------------------------------------------------
    def run(self):
        try:
            self._pub_schema.put(self.schema_json)
            self._publish_event("telemetry_start", "", schema_id=self.schema_id, rates=self.rates)
            stats_period = 1.0 / self.rates["stats_hz"]
            next_stats = time.monotonic() + stats_period
            while True:
                stopping = self._stop_evt.is_set()
                n = self._drain_once()
                self._drain_events()
                now = time.monotonic()
                if now >= next_stats:
                    self._publish_stats()
                    next_stats = max(next_stats + stats_period, now)
                if stopping and n == 0 and len(self.ring) == 0:
                    break
                if n == 0:
                    self._stop_evt.wait(self._idle_sleep)
            self._drain_events()
            self._publish_stats()
            self._publish_event("telemetry_end", "", last_seq=self.seq - 1, sent=self.sent, dropped=self.dropped)
        except BaseException as exc:  # keep the error for the runtime; never propagate into the loop
            self.error = exc

    def _drain_once(self) -> int:
        batch = self.ring.pop_batch(len(self._batch_buf), out=self._batch_buf)
        n = len(batch)
        if n == 0:
            return 0
        self.drained += n
        self._account(batch)
        period = 1.0 / self.rates["state_hz"] if self.rates["state_hz"] > 0 else 0.0
        names = self.state_names
        for i in range(n):
            rec = batch[i]
            st = int(rec["state"])
            if st != self._last_state:
                if self._last_state is not None:
                    frm = names[self._last_state] if self._last_state < len(names) else str(self._last_state)
                    to = names[st] if st < len(names) else str(st)
                    self._publish_event(
                        "state", f"{frm} -> {to}", t=_f(rec["t"]), cycle=int(rec["cycle"]), state=to, previous=frm
                    )
                self._last_state = st
            if period:
                t = float(rec["t"])
                if t + 1e-9 < self._next_state_t:  # tolerance: t = k*T accumulates rounding
                    self.decimated += 1
                    continue
                nt = self._next_state_t + period
                self._next_state_t = nt if nt > t else t + period
            self._put_state(batch[i : i + 1])
        self._last_rec = batch[n - 1].copy()
        return n

    def _put_state(self, recs):
        msg = wire.encode_records(self.schema_id, self.seq, recs)
        self.seq += len(recs)  # seq advances even if put fails, so receivers see the loss as a gap
        try:
            self._pub_state.put(msg)
            self.sent += len(recs)
        except Exception:  # noqa: BLE001
            self.put_errors += len(recs)

    def _new_window(self):
        return {"n": 0, "cycle_sum": 0.0, "cycle_max": 0.0, "late_sum": 0.0, "late_max": 0.0, "cycle_over": 0}

    def _account(self, batch):
        w = self._win
        c = batch["cycle_us"]
        lt = batch["wake_late_us"]
        w["n"] += len(batch)
        w["cycle_sum"] += float(c.sum())
        w["cycle_max"] = max(w["cycle_max"], float(c.max()))
        w["late_sum"] += float(lt.sum())
        w["late_max"] = max(w["late_max"], float(lt.max()))

    def _drain_events(self):
        for t, kind, message, fields in self.events.pop_all():
            self._publish_event(kind, message, wall_time=t, **fields)

    def _publish_event(self, kind, message, **fields):
        ev = {"seq": self.events_sent, "kind": str(kind), "message": str(message), "rig": self.rig}
        ev.setdefault("wall_time", time.time())
        for k, v in fields.items():
            ev[k] = v
        try:
            self._pub_events.put(json.dumps(ev, default=str))
        except Exception:  # noqa: BLE001
            pass
        self.events_sent += 1

    def _publish_stats(self):
        w = self._win
        self._win = self._new_window()
        last = self._last_rec
        st = {
            "rig": self.rig,
            "wall_time": time.time(),
            "window_samples": w["n"],
            "cycle_us_mean": (w["cycle_sum"] / w["n"]) if w["n"] else None,
            "cycle_us_max": w["cycle_max"] if w["n"] else None,
            "wake_late_us_mean": (w["late_sum"] / w["n"]) if w["n"] else None,
            "wake_late_us_max": w["late_max"] if w["n"] else None,
            "telemetry": self.counters(),
        }
        if last is not None:
            code = int(last["state"])
            st.update(
                {
                    "t": _f(last["t"]),
                    "cycle": int(last["cycle"]),
                    "state": code,
                    "state_name": self.state_names[code] if code < len(self.state_names) else str(code),
                    "overruns": int(last["overruns"]),
                    "misses": int(last["misses"]),
                    "faults": int(last["faults"]),
                }
            )
        try:
            self._pub_stats.put(json.dumps(st))
        except Exception:  # noqa: BLE001
            pass
        self.stats_sent += 1
        self._update_status(st)

    def _update_status(self, stats=None):
        self._status = {
            "rig": self.rig,
            "schema_id": self.schema_id,
            "version": wire.WIRE_VERSION,
            "uptime_s": time.monotonic() - self._t_start,
            "rates": self.rates,
            "last_stats": stats,
            "commands": self.commands.stats(),
            "config": self.config,
        }

    # ---- queryables (zenoh threads) ------------------------------------------------------------------------
    def _on_schema_query(self, query):
        try:
            query.reply(wire.key(self.rig, "schema"), self.schema_json, encoding="application/json")
        except Exception:  # noqa: BLE001
            pass

    def _on_status_query(self, query):
        try:
            st = dict(self._status)
            st["telemetry"] = self.counters()
            query.reply(wire.key(self.rig, "status"), json.dumps(st, default=str), encoding="application/json")
        except Exception:  # noqa: BLE001
            pass


def settings_from_rig(rig_cfg: dict) -> dict:
    """Read ``[telemetry]`` from a rig dict: listen, connect, state_hz, stats_hz, command_channel, process
    (publish from a child process, default true; false = a thread of the loop's process), cpus (the child's
    cores, default: see cdpr_rt.runtime.runner)."""
    tel = (rig_cfg or {}).get("telemetry", {}) or {}
    if not isinstance(tel, dict):
        raise ValueError("[telemetry] must be a table")
    known = {"listen", "connect", "mode", "state_hz", "stats_hz", "command_channel", "ring_capacity", "process", "cpus"}
    unknown = set(tel) - known
    if unknown:
        raise ValueError(f"[telemetry] unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    session = {k: tel[k] for k in ("listen", "connect", "mode") if k in tel}
    rates = {k: tel[k] for k in ("state_hz", "stats_hz") if k in tel}
    process = tel.get("process", True)
    if not isinstance(process, bool):
        raise ValueError(f"[telemetry] process must be true or false, got {process!r}")
    cpus = tel.get("cpus")
    if cpus is not None and (
        not isinstance(cpus, list)
        or not cpus
        or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cpus)
    ):
        raise ValueError(f"[telemetry] cpus must be a non-empty list of core numbers, got {cpus!r}")
    return {
        "session": session,
        "rates": rates,
        "command_channel": tel.get("command_channel", False),
        "ring_capacity": tel.get("ring_capacity", 4096),
        "process": process,
        "cpus": cpus,
    }
