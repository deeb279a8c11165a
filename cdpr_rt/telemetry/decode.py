"""Decoding telemetry: schema documents, binary state messages, JSON stats/events.

Nothing here raises into a receive loop: malformed input returns None and is counted in ``Counters``
(by reason), so the monitor and recorder can show how much garbage they saw.
"""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np

from cdpr_rt.errors import DecodeError

from .schema import ALLOWED_BASE, HEADER, HEADER_SIZE, KIND_STATE, MAGIC, WIRE_VERSION, schema_id

MAX_JSON_BYTES = 1 << 20


class Schema:
    """A parsed, validated schema document."""

    def __init__(self, doc: dict):
        if not isinstance(doc, dict):
            raise DecodeError("schema is not a JSON object")
        if doc.get("format") != "cdpr-rt-telemetry":
            raise DecodeError(f"unknown schema format {doc.get('format')!r}")
        if doc.get("version") != WIRE_VERSION:
            raise DecodeError(f"unsupported schema version {doc.get('version')!r} (want {WIRE_VERSION})")
        rec = doc.get("record")
        if not isinstance(rec, dict) or not isinstance(rec.get("fields"), list) or not rec["fields"]:
            raise DecodeError("schema.record.fields missing")
        names, formats, offsets = [], [], []
        for f in rec["fields"]:
            if not isinstance(f, dict):
                raise DecodeError("schema field is not an object")
            name, base, shape, off = f.get("name"), f.get("dtype"), f.get("shape"), f.get("offset")
            if not isinstance(name, str) or not name or name in names:
                raise DecodeError(f"bad or duplicate field name {name!r}")
            if base not in ALLOWED_BASE:
                raise DecodeError(f"field {name}: dtype {base!r} not allowed")
            if (
                not isinstance(shape, list)
                or len(shape) > 2
                or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= 4096 for s in shape)
            ):
                raise DecodeError(f"field {name}: bad shape {shape!r}")
            if not isinstance(off, int) or isinstance(off, bool) or off < 0:
                raise DecodeError(f"field {name}: bad offset {off!r}")
            names.append(name)
            formats.append((base, tuple(shape)) if shape else base)
            offsets.append(off)
        itemsize = rec.get("itemsize")
        if not isinstance(itemsize, int) or isinstance(itemsize, bool) or not (0 < itemsize <= 1 << 20):
            raise DecodeError(f"bad itemsize {itemsize!r}")
        try:
            self.dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})
        except (TypeError, ValueError) as exc:
            raise DecodeError(f"inconsistent record layout: {exc}") from None
        states = doc.get("state_names", [])
        if not isinstance(states, list) or not all(isinstance(s, str) for s in states):
            raise DecodeError("state_names must be a list of strings")
        sid = schema_id(rec["fields"], itemsize, states)
        if doc.get("schema_id") != sid:
            raise DecodeError(f"schema_id {doc.get('schema_id')!r} does not match its content ({sid})")
        self.id = sid
        self.doc = doc
        self.rig = doc.get("rig")
        self.state_names = states
        self.itemsize = itemsize

    def state_name(self, code) -> str:
        code = int(code)
        return self.state_names[code] if 0 <= code < len(self.state_names) else f"state{code}"


def parse_schema(payload) -> Schema:
    """Parse schema bytes/str/dict; raises DecodeError (callers that loop use :meth:`Decoder.set_schema`)."""
    if isinstance(payload, (bytes, bytearray, memoryview)):
        if len(payload) > MAX_JSON_BYTES:
            raise DecodeError("schema too large")
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError("schema is not UTF-8") from None
    if isinstance(payload, str):
        try:
            payload = json.loads(payload)
        except ValueError as exc:
            raise DecodeError(f"schema is not JSON: {exc}") from None
    return Schema(payload)


class Counters(Counter):
    """Counts by name: ``ok``, ``malformed``, and ``malformed.<reason>``."""

    def bad(self, reason: str):
        self["malformed"] += 1
        self[f"malformed.{reason}"] += 1
        return None

    @property
    def malformed(self) -> int:
        return self["malformed"]


class Decoder:
    """Decodes ``state`` messages against the current schema and counts sequence gaps."""

    def __init__(self, schema: Schema | None = None, counters: Counters | None = None):
        self.schema = schema
        self.counters = counters if counters is not None else Counters()
        self.next_seq = None
        self.gaps = 0  # records missing between consecutive messages
        self.received = 0  # records decoded
        self.restarts = 0  # seq went backwards (publisher restarted)

    def set_schema(self, payload) -> bool:
        try:
            s = payload if isinstance(payload, Schema) else parse_schema(payload)
        except DecodeError:
            self.counters.bad("schema")
            return False
        if self.schema is None or s.id != self.schema.id:
            self.next_seq = None
        self.schema = s
        return True

    def decode(self, payload):
        """Return ``(seq, records)`` or None (malformed / unknown schema, counted)."""
        try:
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                payload = payload.to_bytes()  # zenoh.ZBytes
            buf = memoryview(payload).cast("B")
            if len(buf) < HEADER_SIZE:
                return self.counters.bad("short")
            magic, version, kind, sid, seq = HEADER.unpack_from(buf, 0)
            if magic != MAGIC:
                return self.counters.bad("magic")
            if version != WIRE_VERSION or kind != KIND_STATE:
                return self.counters.bad("version")
            if self.schema is None:
                self.counters["no_schema"] += 1
                return None
            if sid != self.schema.id:
                return self.counters.bad("schema_id")
            body = len(buf) - HEADER_SIZE
            if body == 0 or body % self.schema.itemsize:
                return self.counters.bad("length")
            recs = np.frombuffer(buf, dtype=self.schema.dtype, offset=HEADER_SIZE)
        except Exception:  # noqa: BLE001 - never raise into a receive loop
            return self.counters.bad("exception")
        n = len(recs)
        if self.next_seq is not None:
            if seq > self.next_seq:
                self.gaps += seq - self.next_seq
            elif seq < self.next_seq:
                self.restarts += 1
        self.next_seq = seq + n
        self.received += n
        self.counters["ok"] += 1
        return seq, recs


def decode_json(payload, counters: Counters | None = None, what: str = "json"):
    """Decode a JSON object payload (stats, events, status); None if malformed (counted)."""
    counters = counters if counters is not None else Counters()
    try:
        if not isinstance(payload, (bytes, bytearray, str)):
            payload = payload.to_bytes()
        if len(payload) > MAX_JSON_BYTES:
            return counters.bad(f"{what}.size")
        obj = json.loads(payload)
    except Exception:  # noqa: BLE001
        return counters.bad(f"{what}.json")
    if not isinstance(obj, dict):
        return counters.bad(f"{what}.type")
    counters[f"{what}.ok"] += 1
    return obj


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def record_to_dict(rec, schema: Schema | None = None, seq: int | None = None) -> dict:
    """One record as a JSON-able dict (lists for vectors, NaN/inf -> None, plus ``state_name``)."""
    out = {}
    if seq is not None:
        out["seq"] = int(seq)
    for name in rec.dtype.names:
        v = rec[name].tolist()
        out[name] = [_clean(x) for x in v] if isinstance(v, list) else _clean(v)
    if schema is not None and "state" in out:
        out["state_name"] = schema.state_name(out["state"])
    return out
