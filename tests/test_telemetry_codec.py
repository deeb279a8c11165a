"""Wire format, decoder robustness, event queue, command validation (no network)."""

import json
import struct

import numpy as np
import pytest

from cdpr_rt.errors import DecodeError
from cdpr_rt.ipc.ring import make_sample_dtype
from cdpr_rt.telemetry import schema as wire
from cdpr_rt.telemetry.command import CommandChannel, command_channel_enabled
from cdpr_rt.telemetry.decode import Decoder, decode_json, parse_schema, record_to_dict
from cdpr_rt.telemetry.publisher import EventQueue, settings_from_rig

DT = make_sample_dtype(3, 4, 5)


def _recs(n, start=0):
    a = np.zeros(n, DT)
    a["cycle"] = np.arange(start, start + n)
    a["t"] = a["cycle"] * 1e-3
    a["q"] = a["cycle"][:, None] * np.array([1.0, 2.0, 3.0])
    a["tau_meas"] = 10.5
    a["state"] = 3
    return a


def test_schema_round_trip_and_layout():
    doc = wire.build_schema(DT, "rigA")
    s = parse_schema(json.dumps(doc).encode())
    assert s.dtype == DT and s.itemsize == DT.itemsize and s.id == doc["schema_id"]
    assert s.state_name(3) == "running" and s.state_name(99) == "state99"
    f = {x["name"]: x for x in doc["record"]["fields"]}
    assert f["q"] == {"name": "q", "dtype": "<f8", "shape": [3], "offset": 17}
    assert f["state"]["dtype"] == "|u1"
    # a different layout gets a different id
    assert wire.build_schema(make_sample_dtype(3, 4, 6), "rigA")["schema_id"] != doc["schema_id"]


def test_encode_decode_batch_and_gap_counting():
    doc = wire.build_schema(DT, "rigA")
    dec = Decoder()
    assert dec.set_schema(json.dumps(doc))
    seq, r = dec.decode(wire.encode_records(doc["schema_id"], 0, _recs(3)))
    assert seq == 0 and r["cycle"].tolist() == [0, 1, 2] and r["q"][2].tolist() == [2, 4, 6]
    dec.decode(wire.encode_records(doc["schema_id"], 3, _recs(1, 3)))
    dec.decode(wire.encode_records(doc["schema_id"], 10, _recs(2, 10)))  # 4..9 missing
    assert dec.gaps == 6 and dec.received == 6 and dec.counters["ok"] == 3
    d = record_to_dict(r[1], dec.schema, seq=1)
    assert d["seq"] == 1 and d["state_name"] == "running" and d["tau_meas"] == [10.5] * 4


def test_header_is_16_bytes_little_endian():
    msg = wire.encode_records(0xDEADBEEF, 258, _recs(1))
    assert len(msg) == 16 + DT.itemsize
    assert msg[:2] == b"CR" and msg[2] == 1 and msg[3] == 1
    assert struct.unpack_from("<IQ", msg, 4) == (0xDEADBEEF, 258)


def test_malformed_state_messages_are_counted_never_raised():
    doc = wire.build_schema(DT, "rigA")
    sid = doc["schema_id"]
    good = wire.encode_records(sid, 0, _recs(1))
    dec = Decoder()
    assert dec.decode(good) is None and dec.counters["no_schema"] == 1
    dec.set_schema(doc)
    cases = {
        "short": b"CR\x01",
        "magic": b"XX" + good[2:],
        "version": good[:2] + b"\x09" + good[3:],
        "schema_id": wire.encode_records(sid ^ 1, 0, _recs(1)),
        "length": good[:-1],
    }
    for reason, payload in cases.items():
        assert dec.decode(payload) is None, reason
        assert dec.counters[f"malformed.{reason}"] == 1, reason
    assert dec.decode(good[:16]) is None  # header only: no record
    assert dec.decode(12345) is None  # not bytes at all
    assert dec.counters.malformed == len(cases) + 2
    assert dec.decode(good) is not None and dec.received == 1


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d.update(format="other"),
        lambda d: d.update(version=99),
        lambda d: d.update(schema_id=d["schema_id"] + 1),
        lambda d: d["record"]["fields"][0].update(dtype="|O"),
        lambda d: d["record"]["fields"][3].update(shape=[-1]),
        lambda d: d["record"].update(itemsize=4),
        lambda d: d["record"]["fields"].append(dict(d["record"]["fields"][0])),
        lambda d: d.update(state_names="running"),
    ],
)
def test_bad_schemas_rejected(mutate):
    doc = json.loads(json.dumps(wire.build_schema(DT, "rigA")))
    mutate(doc)
    with pytest.raises(DecodeError):
        parse_schema(json.dumps(doc))
    dec = Decoder()
    assert dec.set_schema(json.dumps(doc)) is False and dec.counters["malformed.schema"] == 1


def test_schema_garbage_bytes():
    for junk in (b"\xff\xfe", b"not json", b"[1,2]", b""):
        with pytest.raises(DecodeError):
            parse_schema(junk)


def test_decode_json():
    from cdpr_rt.telemetry.decode import Counters

    c = Counters()
    assert decode_json(b'{"a": 1}', c, "stats") == {"a": 1}
    assert decode_json(b"[1]", c, "stats") is None
    assert decode_json(b"\xff", c, "events") is None
    assert c["malformed.stats.type"] == 1 and c["malformed.events.json"] == 1 and c.malformed == 2


def test_event_queue_bounded_and_counts_drops():
    q = EventQueue(maxlen=3)
    for i in range(5):
        q.push("fault", f"reason {i}", cable=i)
    assert q.dropped == 2
    evs = q.pop_all()
    assert [e[2] for e in evs] == ["reason 2", "reason 3", "reason 4"] and evs[0][3] == {"cable": 2}
    assert q.dropped == 2 and q.pop_all() == []


def test_settings_from_rig():
    s = settings_from_rig({"telemetry": {"listen": ["tcp/127.0.0.1:7000"], "state_hz": 50, "command_channel": True}})
    assert s["session"] == {"listen": ["tcp/127.0.0.1:7000"]} and s["rates"] == {"state_hz": 50}
    assert s["command_channel"] is True
    with pytest.raises(ValueError, match="statehz"):
        settings_from_rig({"telemetry": {"statehz": 5}})


# ---- command channel (transport-independent part) ---------------------------------------------------------
def test_command_channel_enabled_only_by_true():
    assert command_channel_enabled({}) is False
    assert command_channel_enabled({"telemetry": {}}) is False
    assert command_channel_enabled({"telemetry": {"command_channel": True}}) is True
    with pytest.raises(ValueError, match="command_channel"):
        command_channel_enabled({"telemetry": {"command_channel": "yes"}})


def test_disabled_channel_accepts_nothing():
    ch = CommandChannel(enabled=False)
    ok, body = ch.handle("start", b"{}")
    assert not ok and ch.poll() is None and ch.accepted == 0


def _traj(*pts):
    return json.dumps({"poses": [{"t": t, "q": q} for t, q in pts]}).encode()


def test_command_validation():
    seen = []

    def validator(t, q):
        seen.append((t.copy(), q.copy()))
        bad = np.nonzero(np.abs(q[:, 0]) > 1.0)[0]
        return (False, f"pose {bad[0]} outside the workspace") if len(bad) else (True, "ok")

    ch = CommandChannel(enabled=True, trajectory_validator=validator, dof=3, maxsize=4)
    assert ch.handle("start", b"")[0]
    assert ch.handle("stop", b'{"reason": "operator"}')[0]
    ok, body = ch.handle("trajectory", _traj((0, [0, 0, 0]), (0.5, [0.1, 0, 0])))
    assert ok and body["message"] == "trajectory accepted (2 poses)"
    ok, body = ch.handle("trajectory", _traj((0, [0, 0, 0]), (0.5, [2.0, 0, 0])))
    assert not ok and body["error"] == "pose 1 outside the workspace"
    malformed = [
        ("start", b"{not json"),
        ("start", b"[]"),
        ("stop", b'{"speed": 3}'),
        ("stop", b'{"reason": 5}'),
        ("trajectory", b"{}"),
        ("trajectory", b'{"poses": []}'),
        ("trajectory", _traj((0, [0, 0, 0]), (0, [0, 0, 0]))),  # t not increasing
        ("trajectory", _traj((0, [0, 0]))),  # wrong dof
        ("trajectory", _traj((-1, [0, 0, 0]))),  # negative t
        ("trajectory", b'{"poses": [{"t": 0, "q": [0, 0, NaN]}]}'),  # non-finite
        ("trajectory", b'{"poses": [{"t": 0, "q": [0, 0, 0], "x": 1}]}'),
        ("reboot", b"{}"),
    ]
    for kind, payload in malformed:
        ok, body = ch.handle(kind, payload)
        assert not ok and body["ok"] is False and body["error"], (kind, payload)
    assert ch.malformed == len(malformed) and ch.rejected == 1 and ch.accepted == 3
    cmds = [ch.poll() for _ in range(4)]
    assert [c.kind for c in cmds[:3]] == ["start", "stop", "trajectory"] and cmds[3] is None
    assert cmds[1].args == {"reason": "operator"}
    assert cmds[2].q.shape == (2, 3) and cmds[2].t.tolist() == [0, 0.5]
    assert len(seen) == 2  # the validator only sees structurally valid trajectories


def test_command_queue_full_and_validator_exception():
    def boom(t, q):
        raise RuntimeError("kaput")

    ch = CommandChannel(enabled=True, trajectory_validator=boom, maxsize=1)
    assert ch.handle("start", b"{}")[0]
    ok, body = ch.handle("stop", b"{}")
    assert not ok and "busy" in body["error"]
    ok, body = ch.handle("trajectory", _traj((0, [0.0])))
    assert not ok and "kaput" in body["error"]
