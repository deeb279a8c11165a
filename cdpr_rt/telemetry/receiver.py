"""Receiving side shared by the monitor and the recorder.

Zenoh callbacks only copy the payload into a queue (cheap, never raise); the caller's thread decodes with
:meth:`Receiver.poll`, so a malformed message is counted and dropped without touching Zenoh's threads.

The callbacks run on Zenoh's own receiving thread (``indirect=False``): zenoh-python's default gives every
subscriber its own thread, and then an ``events`` message (``telemetry_end``) can be queued before the last
``state`` batch published ahead of it. On one thread the queue holds the messages in the order the link
delivered them.
"""

from __future__ import annotations

import queue
import time

import zenoh

from cdpr_rt.errors import DecodeError, TelemetryError

from .decode import Counters, Decoder, decode_json, parse_schema
from .schema import key, validate_rig_name
from .zenoh_session import open_session


def _rig_of(keyexpr: str):
    parts = str(keyexpr).split("/")
    return parts[1] if len(parts) == 3 and parts[0] == "cdpr" else None


class Receiver:
    """Subscribe to ``cdpr/<rig>/{state,stats,events,schema}`` on a session connected to ``connect``."""

    def __init__(self, connect, rig: str | None = None, session=None, query_timeout: float = 2.0):
        self._own = session is None
        self.session = session if session is not None else open_session(connect=connect)
        self.counters = Counters()
        self.decoder = Decoder(counters=self.counters)
        self.rig = validate_rig_name(rig) if rig is not None else None
        self.query_timeout = query_timeout
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._subs = []
        self._last_schema_query = -1e9
        self._seen_mismatches = 0

    # ---- setup ---------------------------------------------------------------------------------------------
    def discover(self) -> list[str]:
        """Rig names answering ``cdpr/*/schema``."""
        rigs = []
        for reply in self.session.get("cdpr/*/schema", timeout=self.query_timeout):
            ok = reply.ok
            if ok is None:
                continue
            r = _rig_of(ok.key_expr)
            if r and r not in rigs:
                rigs.append(r)
        return rigs

    def resolve_rig(self, wait: float = 0.0) -> str:
        end = time.monotonic() + wait
        while self.rig is None:
            rigs = self.discover()
            if len(rigs) == 1:
                self.rig = rigs[0]
            elif len(rigs) > 1:
                raise TelemetryError(f"several rigs answer: {', '.join(sorted(rigs))}; choose one with --rig")
            elif time.monotonic() >= end:
                raise TelemetryError("no rig answered cdpr/*/schema (is the controller running and reachable?)")
        return self.rig

    def subscribe(self):
        for leaf in ("schema", "state", "stats", "events"):
            self._subs.append(
                self.session.declare_subscriber(
                    key(self.rig, leaf),
                    zenoh.handlers.Callback(lambda s, leaf=leaf: self._enqueue(leaf, s), indirect=False),
                )
            )
        self.query_schema()

    def _enqueue(self, leaf, sample):
        try:
            self._q.put((leaf, sample.payload.to_bytes(), time.time_ns()))
        except Exception:  # noqa: BLE001 - never raise into zenoh
            self.counters["callback_errors"] += 1

    def query_schema(self) -> bool:
        self._last_schema_query = time.monotonic()
        got = False
        for reply in self.session.get(key(self.rig, "schema"), timeout=self.query_timeout):
            ok = reply.ok
            if ok is None:
                continue
            got = self.decoder.set_schema(ok.payload.to_bytes()) or got
        return got

    def status(self) -> dict | None:
        for reply in self.session.get(key(self.rig, "status"), timeout=self.query_timeout):
            if reply.ok is not None:
                return decode_json(reply.ok.payload.to_bytes(), self.counters, "status")
        return None

    # ---- receive -------------------------------------------------------------------------------------------
    def poll(self, timeout: float | None = 0.1):
        """Next decoded item: ``("state", seq, records, recv_ns)``, ``("stats"|"events", dict, recv_ns)``,
        ``("schema", Schema, recv_ns)``; None on timeout or after a malformed message (counted)."""
        try:
            leaf, data, ns = self._q.get(timeout=timeout) if timeout else self._q.get_nowait()
        except queue.Empty:
            self._maybe_requery()
            return None
        if leaf == "state":
            res = self.decoder.decode(data)
            if res is None:
                self._maybe_requery()
                return None
            return ("state", res[0], res[1], ns)
        if leaf == "schema":
            try:
                s = parse_schema(data)
            except DecodeError:
                self.counters.bad("schema")
                return None
            self.decoder.set_schema(s)
            return ("schema", s, ns)
        obj = decode_json(data, self.counters, leaf)
        if obj is None:
            return None
        return (leaf, obj, ns)

    def pending(self) -> int:
        return self._q.qsize()

    def _maybe_requery(self):
        # no schema yet, or samples with another schema id: ask again, at most once a second
        mismatches = self.counters["malformed.schema_id"]
        if (
            self.decoder.schema is None or mismatches != self._seen_mismatches
        ) and time.monotonic() - self._last_schema_query > 1.0:
            self._seen_mismatches = mismatches
            try:
                self.query_schema()
            except Exception:  # noqa: BLE001
                self.counters["schema_query_errors"] += 1

    def close(self):
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs = []
        if self._own:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
