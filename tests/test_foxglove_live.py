"""The live view: `cdpr-rt foxglove` serves the Zenoh telemetry over the Foxglove WebSocket protocol v1.

The client here is independent of the server's code: the `websockets` package's own client, the protocol's JSON
messages and the Message Data frame (opcode 0x01, uint32 LE subscription id, uint64 LE log time, payload) decoded
by hand. Every subprocess started is stopped in a fixture teardown, by PID.
"""

import argparse
import json
import struct

import numpy as np
import pytest

pytest.importorskip("zenoh")
websockets = pytest.importorskip("websockets")

from websockets.exceptions import InvalidHandshake  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from cdpr_rt.runtime.runner import _start_telemetry  # noqa: E402
from cdpr_rt.telemetry.foxglove_ws import FoxgloveServer, is_loopback  # noqa: E402
from tests.test_recording_schema import plain_type_problems, validate  # noqa: E402
from tests.test_telemetry_hil import cycle_of, hil, telemetry_rig  # noqa: E402
from tests.test_telemetry_zenoh import free_port, procs  # noqa: E402, F401

SUB = "foxglove.websocket.v1"


def recv_json(ws, timeout=60.0):
    msg = ws.recv(timeout=timeout)
    assert isinstance(msg, str), f"expected a JSON text message, got {len(msg)} bytes"
    return json.loads(msg)


def message_data(frame: bytes):
    """(subscription id, log time ns, decoded JSON) of a Message Data frame."""
    assert frame[0] == 0x01, frame[:1]
    sub, ns = struct.unpack_from("<IQ", frame, 1)
    return sub, ns, json.loads(frame[13:])


def test_live_view_serves_state_and_scene_of_a_simulated_run(procs, tmp_path):  # noqa: F811
    """A lockstep closed-loop run with telemetry (every sample) watched through `cdpr-rt foxglove`: the client
    gets serverInfo and the advertised channels with their JSON schemas, subscribes to state, scene and events,
    and decodes every state sample as the loop computed it and one scene entity per cable at the loop's pose."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    with hil(tmp_path, lockstep=True, mutate=telemetry_rig(ep)) as (rt, _sim):
        tele = _start_telemetry(rt.rig, rt, argparse.Namespace(telemetry_port=None))
        stopped = False
        try:
            fox = procs.start("foxglove", "--connect", ep, "--port", port, "--wait", 60)
            fox.wait_subscribed()  # printed after the WebSocket server is listening
            assert tele.wait_for_subscribers(60) and tele.wait_for_subscribers(60, "events"), "nobody subscribed"
            name = rt.rig.name
            want = {f"cdpr/{name}/{leaf}" for leaf in ("state", "stats", "events", "scene", "tf")}
            with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUB], open_timeout=60, max_size=None) as ws:
                assert ws.subprotocol == SUB
                info = recv_json(ws)
                assert info["op"] == "serverInfo" and info["capabilities"] == []
                assert info["supportedEncodings"] == ["json"] and isinstance(info["name"], str)
                channels = {}
                while set(channels) != want:  # the state channel comes with the telemetry schema
                    msg = recv_json(ws)
                    assert msg["op"] == "advertise", msg
                    channels.update({ch["topic"]: ch for ch in msg["channels"]})
                assert set(channels) == want
                schemas = {}
                for topic, ch in channels.items():
                    assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", topic
                    sch = json.loads(ch["schema"])
                    assert sch["title"] == ch["schemaName"] and plain_type_problems(sch) == [], topic
                    schemas[topic] = sch
                assert channels[f"cdpr/{name}/scene"]["schemaName"] == "foxglove.SceneUpdate"
                assert channels[f"cdpr/{name}/tf"]["schemaName"] == "foxglove.FrameTransform"
                subs = {7: f"cdpr/{name}/state", 8: f"cdpr/{name}/scene", 9: f"cdpr/{name}/events"}
                ws.send(
                    json.dumps(
                        {
                            "op": "subscribe",
                            "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()],
                        }
                    )
                )
                # an op the server does not support: its status answer says the subscribe before it was handled
                ws.send(json.dumps({"op": "getParameters", "parameterNames": []}))
                st = recv_json(ws)
                assert st["op"] == "status" and st["level"] == 1 and "getParameters" in st["message"], st
                res = rt.run(1.0)
                tele.stop()  # publishes telemetry_end
                stopped = True
                got = {t: [] for t in subs.values()}
                while True:
                    frame = ws.recv(timeout=60)
                    assert isinstance(frame, bytes), frame
                    sub, ns, d = message_data(frame)
                    got[subs[sub]].append((ns, d))
                    if subs[sub].endswith("/events") and d.get("kind") == "telemetry_end":
                        break
        finally:
            if not stopped:
                tele.stop()
        fox.interrupt()
        fox_out, fox_err = fox.communicate(timeout=60)
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    assert fox.returncode == 0, fox_err[-2000:]
    n = res["cycles"]

    # every state sample, as the loop computed it, valid against the advertised schema
    states = got[f"cdpr/{name}/state"]
    sch = schemas[f"cdpr/{name}/state"]
    assert [d["seq"] for _, d in states] == list(range(n))
    assert [d["cycle"] for _, d in states] == list(range(n))
    assert all(validate(d, sch) == [] for _, d in states)
    assert all(d["t"] == d["cycle"] * rt.T for _, d in states)  # the loop's lockstep clock, bit for bit
    assert np.array_equal(np.array([d["cycle_us"] for _, d in states], np.float32), rt.stats.compute_us[:n])
    logs = [ns for ns, _ in states]
    assert all(b > a for a, b in zip(logs, logs[1:]))
    offset = logs[0] - round(states[0][1]["t"] * 1e9)
    assert all(ns == offset + round(d["t"] * 1e9) for ns, d in states)  # log time: the loop's t on one offset
    s = rt.series
    ks = cycle_of(rt, s["t"], res["run_t0"])
    assert len(ks) > 50
    for i, k in enumerate(ks):
        d = states[k][1]
        for field in ("q", "q_des", "tau_meas", "tau_des", "theta_hat"):
            assert d[field] == s[field][i].tolist(), (field, k)
        assert d["delta_hat"] == s["delta_hat"][i]

    # the scene at 20 Hz of sample time, each on the log time of its state sample: one entity per cable
    scenes = got[f"cdpr/{name}/scene"]
    by_time = {ns: d for ns, d in states}
    assert len(scenes) == pytest.approx(n * rt.T / 0.05, abs=1)
    g, tension = rt.rig.geometry, rt.rig.tension
    for ns, sc in scenes:
        assert validate(sc, schemas[f"cdpr/{name}/scene"]) == []
        d = by_time[ns]
        cables = [e for e in sc["entities"] if e["id"].startswith("cable_")]
        assert [e["id"] for e in cables] == [f"cable_{i}" for i in range(g.n)]
        Bw, _ = g.attachments_world(np.array(d["q"]))
        for i, e in enumerate(cables):
            (line,) = e["lines"]
            p0, p1 = line["points"]
            assert [p0["x"], p0["y"]] == pytest.approx(g.A[i][:2].tolist(), abs=1e-12)
            assert [p1["x"], p1["y"]] == pytest.approx(Bw[i][:2].tolist(), abs=1e-12)
            u = np.clip((d["tau_meas"][i] - tension["t_min"]) / (tension["t_max"] - tension["t_min"]), 0, 1)
            assert line["color"]["r"] == pytest.approx(u)

    # the command's summary: nothing dropped for this viewer, which read as it went
    summary = json.loads(fox_out.strip().splitlines()[-1])
    assert summary["samples"] == n and summary["gaps"] == 0
    assert summary["server"]["connections"] == 1 and summary["server"]["dropped"] == 0
    assert summary["server"]["sent"] == sum(len(v) for v in got.values())


@pytest.fixture
def server():
    srv = FoxgloveServer("127.0.0.1", 0, queue_size=16)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


def test_a_viewer_that_does_not_read_never_blocks_the_feed(server):
    """A subscribed client that reads nothing: add_message keeps returning, the oldest frames are dropped and
    counted, and the newest arrive once the client reads."""
    sid = server.register_schema(
        "S", "jsonschema", b'{"title":"S","type":"object","properties":{"k":{"type":"integer"}}}'
    )
    cid = server.register_channel("cdpr/x/state", "json", sid)
    total = 50_000
    with connect(f"ws://127.0.0.1:{server.port}", subprotocols=[SUB], open_timeout=60, max_size=None) as ws:
        assert recv_json(ws)["op"] == "serverInfo"
        assert [ch["id"] for ch in recv_json(ws)["channels"]] == [cid]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": cid}]}))
        ws.send(json.dumps({"op": "nothing"}))
        assert recv_json(ws)["op"] == "status"  # the subscribe before it is in place
        payload = b"x" * 1000  # frames that fill the socket buffers long before the end
        for k in range(total - 1):
            server.add_message(cid, k, k, payload)
        server.add_message(cid, total - 1, total - 1, json.dumps({"k": total - 1}).encode())
        st = server.stats()
        (client,) = st["clients"]
        assert st["messages"] == total and client["dropped"] > 0
        received, last = 0, -1
        while last != total - 1:  # frames in order, the newest last
            frame = ws.recv(timeout=60)
            opcode, sub, ns = struct.unpack_from("<BIQ", frame)
            assert opcode == 1 and sub == 3 and ns > last
            received, last = received + 1, ns
        assert json.loads(frame[13:]) == {"k": total - 1}
        assert received == total - client["dropped"]  # every frame not dropped arrived


def test_a_client_without_the_subprotocol_is_refused(server):
    with pytest.raises(InvalidHandshake):
        with connect(f"ws://127.0.0.1:{server.port}", open_timeout=60) as ws:
            ws.recv(timeout=60)


def test_bad_client_messages_get_a_status_and_a_new_schema_is_readvertised(server):
    """Malformed or unsupported client messages are answered with a status error and change nothing; a channel
    registered again for a topic (a new state schema) unadvertises the old id and drops its subscription."""
    sid = server.register_schema("S", "jsonschema", b'{"title":"S","type":"object","properties":{}}')
    old = server.register_channel("cdpr/x/state", "json", sid)
    with connect(f"ws://127.0.0.1:{server.port}", subprotocols=[SUB], open_timeout=60, max_size=None) as ws:
        recv_json(ws)  # serverInfo
        recv_json(ws)  # advertise
        for bad in (
            "not json",
            json.dumps([1, 2]),
            json.dumps({"op": "subscribe", "subscriptions": [{"id": -1, "channelId": old}]}),
            json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": old + 99}]}),
            json.dumps({"op": "unsubscribe", "subscriptionIds": "all"}),
            b"\x02binary",
        ):
            ws.send(bad)
            st = recv_json(ws)
            assert st["op"] == "status" and st["level"] == 2, (bad, st)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": old}]}))
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": old}]}))  # again: refused
        assert recv_json(ws)["level"] == 2
        (client,) = server.stats()["clients"]
        assert client["subscriptions"] == 1
        new = server.register_channel("cdpr/x/state", "json", sid)
        assert new != old
        assert recv_json(ws) == {"op": "unadvertise", "channelIds": [old]}
        assert [ch["id"] for ch in recv_json(ws)["channels"]] == [new]
        server.add_message(old, 1, 1, b"{}")  # the old channel: nobody is subscribed any more
        server.add_message(new, 2, 2, b"{}")
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 2, "channelId": new}]}))
        ws.send(json.dumps({"op": "barrier"}))
        assert recv_json(ws)["op"] == "status"
        server.add_message(new, 3, 3, b'{"k":3}')
        frame = ws.recv(timeout=60)
        assert struct.unpack_from("<BIQ", frame) == (1, 2, 3) and json.loads(frame[13:]) == {"k": 3}


@pytest.mark.parametrize(
    "host,loop",
    [
        ("127.0.0.1", True),
        ("127.5.0.1", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("192.168.1.10", False),
        ("rig-pc", False),
    ],
)
def test_loopback_hosts(host, loop):
    assert is_loopback(host) is loop
