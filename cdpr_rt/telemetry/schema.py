"""Telemetry wire format: the schema document and the binary sample header.

A ``state`` message is ``HEADER + n * itemsize`` bytes: the 16-byte header followed by ``n >= 1`` raw records
of the ring's numpy dtype (little-endian, packed). The header is ``struct "<2sBBIQ"``:

    magic   2s   b"CR"
    version u1   WIRE_VERSION (1)
    kind    u1   1 = state records
    schema  u4   schema id (crc32 of the canonical schema, see :func:`schema_id`)
    seq     u8   sequence number of the first record; the following records have seq+1, seq+2, ...

The schema (JSON, published once on ``cdpr/<rig>/schema`` and answered by the queryable of the same key) names
every field with its dtype, shape and byte offset, so a receiver in any language can decode the records.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

WIRE_VERSION = 1
MAGIC = b"CR"
KIND_STATE = 1
HEADER = struct.Struct("<2sBBIQ")
HEADER_SIZE = HEADER.size  # 16

# Supervisor state codes carried in the ``state`` field (design section 7). The runtime may pass its own list.
DEFAULT_STATE_NAMES = ("init", "configured", "armed", "running", "stopping", "stopped", "fault")

# the only base types a schema may use (keeps hostile schemas from building object dtypes)
ALLOWED_BASE = {"<f8", "<f4", "<u8", "<u4", "<u2", "|u1", "<i8", "<i4", "<i2", "|i1"}

KEYS = ("state", "stats", "events", "schema", "status")


def key(rig: str, leaf: str) -> str:
    return f"cdpr/{rig}/{leaf}"


def validate_rig_name(rig: str) -> str:
    if not isinstance(rig, str) or not rig or any(c in rig for c in "/*$?#") or rig.strip() != rig:
        raise ValueError(f"rig name {rig!r} cannot be used in a key expression (no '/', '*', '$', '?', '#')")
    return rig


def _fields(dtype: np.dtype) -> list[dict]:
    out = []
    for name in dtype.names:
        sub, off = dtype.fields[name][:2]
        base, shape = (sub.base, list(sub.shape)) if sub.subdtype is not None else (sub, [])
        out.append({"name": name, "dtype": base.str, "shape": shape, "offset": int(off)})
    return out


def schema_id(record_fields: list[dict], itemsize: int, state_names) -> int:
    canon = json.dumps(
        {"v": WIRE_VERSION, "fields": record_fields, "itemsize": itemsize, "states": list(state_names)},
        sort_keys=True,
        separators=(",", ":"),
    )
    return zlib.crc32(canon.encode()) & 0xFFFFFFFF


def build_schema(dtype: np.dtype, rig: str, state_names=DEFAULT_STATE_NAMES, extra: dict | None = None) -> dict:
    dtype = np.dtype(dtype)
    fields = _fields(dtype)
    for f in fields:
        if f["dtype"] not in ALLOWED_BASE:
            raise ValueError(f"field {f['name']}: dtype {f['dtype']} not allowed on the wire")
    sid = schema_id(fields, dtype.itemsize, state_names)
    doc = {
        "format": "cdpr-rt-telemetry",
        "version": WIRE_VERSION,
        "schema_id": sid,
        "rig": rig,
        "header": {
            "struct": HEADER.format,
            "size": HEADER_SIZE,
            "magic": MAGIC.decode(),
            "fields": ["magic", "version", "kind", "schema_id", "seq"],
            "kind_state": KIND_STATE,
        },
        "record": {"itemsize": dtype.itemsize, "byteorder": "little", "fields": fields},
        "state_names": list(state_names),
    }
    if extra:
        doc["extra"] = extra
    return doc


def encode_header(sid: int, seq: int, kind: int = KIND_STATE) -> bytes:
    return HEADER.pack(MAGIC, WIRE_VERSION, kind, sid, seq)


def encode_records(sid: int, seq: int, records: np.ndarray) -> bytes:
    return HEADER.pack(MAGIC, WIRE_VERSION, KIND_STATE, sid, seq) + np.ascontiguousarray(records).tobytes()
