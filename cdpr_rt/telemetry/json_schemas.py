"""JSON schemas of the recorded channels (state, stats, events) and :func:`conform`, which makes a message fit one.

Every field has one plain type: ``number``, ``integer``, ``string``, ``boolean``, an ``array`` with one item
type (and its length as ``minItems`` / ``maxItems`` where it is fixed), an ``object`` with its ``properties``.
A value that cannot have its declared type (NaN, a vector with a non-finite element, a string where a number is
declared) is left out of the message; :func:`conform` returns what it left out so the caller can say so.
"""

from __future__ import annotations

import math

STATE_SCHEMA_NAME = "cdpr_rt.State"
STATS_SCHEMA_NAME = "cdpr_rt.Stats"
EVENTS_SCHEMA_NAME = "cdpr_rt.Event"

NUM = {"type": "number"}
INT = {"type": "integer"}
STR = {"type": "string"}
MISSING_FIELD = {"type": "array", "items": STR, "description": "fields left out: not finite or not of their type"}
EXTRA_FIELD = {"type": "string", "description": "JSON object of the fields the schema does not declare"}


def _obj(title: str | None = None, **props) -> dict:
    d = {"type": "object", "properties": props}
    if title:
        d = {"title": title, **d}
    return d


def state_json_schema(schema) -> dict:
    """JSON schema of one recorded state message, from the telemetry schema (``decode.Schema``)."""
    props = {"seq": INT, "state_name": STR, "e_norm": NUM}
    for f in schema.doc["record"]["fields"]:
        kind = NUM if f["dtype"][1] == "f" else INT
        shape = f["shape"]
        if shape:
            n = math.prod(shape)
            if len(shape) == 1:
                props[f["name"]] = {"type": "array", "items": kind, "minItems": n, "maxItems": n}
            else:
                row = {"type": "array", "items": kind, "minItems": shape[1], "maxItems": shape[1]}
                props[f["name"]] = {"type": "array", "items": row, "minItems": shape[0], "maxItems": shape[0]}
        else:
            props[f["name"]] = kind
    props["missing"] = MISSING_FIELD
    return _obj(STATE_SCHEMA_NAME, **props)


# what the publisher sends on cdpr/<rig>/stats (publisher.TelemetryThread._publish_stats and counters())
TELEMETRY_COUNTERS = _obj(
    **{
        k: INT
        for k in (
            "seq",
            "sent",
            "dropped",
            "ring_dropped",
            "put_errors",
            "decimated",
            "drained",
            "ring_pushed",
            "ring_queued",
            "events_sent",
            "events_dropped",
            "stats_sent",
        )
    }
)
STATS_SCHEMA = _obj(
    STATS_SCHEMA_NAME,
    rig=STR,
    wall_time=NUM,
    window_samples=INT,
    cycle_us_mean=NUM,
    cycle_us_max=NUM,
    wake_late_us_mean=NUM,
    wake_late_us_max=NUM,
    telemetry=TELEMETRY_COUNTERS,
    t=NUM,
    cycle=INT,
    state=INT,
    state_name=STR,
    overruns=INT,
    misses=INT,
    faults=INT,
    missing=MISSING_FIELD,
    extra=EXTRA_FIELD,
)

# what the publisher sends on cdpr/<rig>/events: its own (state changes seen in the samples, telemetry_start,
# telemetry_end) and the loop's (supervisor state changes and faults, with the loop time t; ``cable`` as in
# EventQueue's example)
EVENTS_SCHEMA = _obj(
    EVENTS_SCHEMA_NAME,
    seq=INT,
    kind=STR,
    message=STR,
    rig=STR,
    wall_time=NUM,
    t=NUM,
    cycle=INT,
    state=STR,
    previous=STR,
    schema_id=INT,
    rates=_obj(state_hz=NUM, stats_hz=NUM),
    last_seq=INT,
    sent=INT,
    dropped=INT,
    cable=INT,
    truncated={"type": "boolean"},
    missing=MISSING_FIELD,
    extra=EXTRA_FIELD,
)

_ABSENT = object()


def _fit(v, sch):
    """``v`` as of type ``sch`` or _ABSENT (object fields are handled by :func:`conform`)."""
    t = sch["type"]
    if t == "number":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return _ABSENT
        return v
    if t == "integer":
        return v if isinstance(v, int) and not isinstance(v, bool) else _ABSENT
    if t == "string":
        return v if isinstance(v, str) else _ABSENT
    if t == "boolean":
        return v if isinstance(v, bool) else _ABSENT
    if t == "array":
        if not isinstance(v, list):
            return _ABSENT
        if not sch.get("minItems", 0) <= len(v) <= sch.get("maxItems", len(v)):
            return _ABSENT
        out = [_fit(x, sch["items"]) for x in v]
        return _ABSENT if any(x is _ABSENT for x in out) else out
    return _ABSENT


def conform(obj: dict, sch: dict, prefix: str = ""):
    """``(message, missing, extra)``: the fields of ``obj`` that fit ``sch`` (an object schema), the names of
    the declared fields left out (None / non-finite / wrong type; dotted for nested objects), and the fields
    the schema does not declare (by dotted name, values as given)."""
    out, missing, extra = {}, [], {}
    props = sch["properties"]
    for k, v in obj.items():
        name = prefix + k
        p = props.get(k)
        if p is None:
            extra[name] = v
            continue
        if p["type"] == "object":
            if isinstance(v, dict):
                out[k], m, e = conform(v, p, name + ".")
                missing += m
                extra.update(e)
            else:
                missing.append(name)
            continue
        fv = _fit(v, p)
        if fv is _ABSENT:
            missing.append(name)
            if v is not None and not (isinstance(v, (float, list))):
                extra[name] = v  # a value of another type: kept, as text
        else:
            out[k] = fv
    return out, missing, extra
