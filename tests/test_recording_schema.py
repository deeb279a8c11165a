"""Recordings Foxglove opens: read back with the official ``mcap`` reader, every channel's JSON schema has plain
field types and every object its properties, every message validates against its schema, log times strictly
increase within each channel and come from the loop's sample time.

The validator here is written for the subset of JSON schema the recorder uses (type, properties, items,
minItems, maxItems), independent of the recorder's code. Every thread and subprocess started is stopped in a
fixture teardown, by PID.
"""

import argparse
import json
import math

import numpy as np
import pytest

pytest.importorskip("zenoh")

from mcap.reader import make_reader  # noqa: E402

from cdpr_rt.cli import main  # noqa: E402
from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype  # noqa: E402
from cdpr_rt.runtime.runner import _start_telemetry  # noqa: E402
from cdpr_rt.telemetry.publisher import EventQueue, TelemetryThread  # noqa: E402
from cdpr_rt.telemetry.recorder import load_series  # noqa: E402
from tests.conftest import CONFIG  # noqa: E402
from tests.test_telemetry_hil import hil, telemetry_rig  # noqa: E402
from tests.test_telemetry_zenoh import RIG, fill, free_port, procs  # noqa: E402, F401

PLAIN = {"number", "integer", "string", "boolean", "array", "object"}


def plain_type_problems(sch, path="$"):
    """Every place in a JSON schema where a field is not one plain type or an object lacks its properties."""
    out = []
    t = sch.get("type")
    if not isinstance(t, str) or t not in PLAIN:
        return [f"{path}: type {t!r}"]
    if t == "object":
        props = sch.get("properties")
        if not isinstance(props, dict) or not props:
            return [f"{path}: object without properties"]
        for k, p in props.items():
            out += plain_type_problems(p, f"{path}.{k}")
    elif t == "array":
        if not isinstance(sch.get("items"), dict):
            return [f"{path}: array without one item schema"]
        out += plain_type_problems(sch["items"], f"{path}[]")
    return out


def validate(v, sch, path="$"):
    """Errors of value ``v`` against ``sch`` (the subset above); extra object fields are errors too."""
    t = sch["type"]
    if t == "object":
        if not isinstance(v, dict):
            return [f"{path}: not an object"]
        errs = [f"{path}.{k}: not declared" for k in v if k not in sch["properties"]]
        for k, x in v.items():
            if k in sch["properties"]:
                errs += validate(x, sch["properties"][k], f"{path}.{k}")
        return errs
    if t == "array":
        if not isinstance(v, list):
            return [f"{path}: not an array"]
        if not sch.get("minItems", 0) <= len(v) <= sch.get("maxItems", math.inf):
            return [f"{path}: {len(v)} items"]
        return [e for i, x in enumerate(v) for e in validate(x, sch["items"], f"{path}[{i}]")]
    ok = {
        "number": isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
        "integer": isinstance(v, int) and not isinstance(v, bool),
        "string": isinstance(v, str),
        "boolean": isinstance(v, bool),
    }[t]
    return [] if ok else [f"{path}: {v!r} is not {t}"]


def test_validator_catches_what_foxglove_rejects():
    assert plain_type_problems({"type": "object", "properties": {"a": {"type": ["number", "null"]}}})
    assert plain_type_problems({"type": "object"})
    assert plain_type_problems({"type": "array", "items": {"type": "object"}})
    sch = {
        "type": "object",
        "properties": {"a": {"type": "number"}, "v": {"type": "array", "items": {"type": "number"}}},
    }
    assert not plain_type_problems(sch)
    assert validate({"a": None}, sch) and validate({"v": [1.0, None]}, sch) and validate({"b": 1}, sch)
    assert not validate({"a": 1.5, "v": [1, 2.0]}, sch)


def read(path):
    """Per topic: (schema dict, [(log_time, publish_time, message dict)]), with the official reader."""
    out = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            assert channel.message_encoding == "json"
            text = message.data.decode()
            assert "NaN" not in text and "Infinity" not in text  # strict JSON
            entry = out.setdefault(channel.topic, (json.loads(schema.data), []))
            entry[1].append((message.log_time, message.publish_time, json.loads(text)))
    return out


def record_stream(procs, tmp_path, n=400, nan_cycles=(), rig_name=RIG, config=None):  # noqa: F811
    """Publish ``n`` samples of ``fill`` (cycle 201 sharing cycle 200's t; NaN tensions in ``nan_cycles``) and a
    fault event through a TelemetryThread, recorded by ``cdpr-rt record``; the file and the summary."""
    ring = LocalRing(make_sample_dtype(3, 4, 6), 1024)
    events = EventQueue()
    ep = f"tcp/127.0.0.1:{free_port()}"
    tt = TelemetryThread(ring, rig_name, {"listen": [ep]}, {"state_hz": 0}, events=events, config=config)
    tt.start()
    try:
        out = tmp_path / "rec.mcap"
        rec = procs.start("record", "--connect", ep, "--rig", rig_name, "--out", str(out), "--until-end")
        assert tt.wait_for_subscribers(60) and tt.wait_for_subscribers(60, key="events"), "recorder not matched"
        rec.wait_subscribed(120)
        events.push("fault", "tension 2 above t_max", cable=2, trigger="tension", t=0.05)
        for k in range(n):  # the ring holds them all: no pacing needed
            r = ring.push()
            fill(r, k)
            if k in nan_cycles:
                r["tau_meas"][2] = np.nan  # a load cell without a reading
                r["delta_hat"] = np.nan
            if k == 201:
                r["t"] = 200 * 1e-3  # two samples sharing a t
            ring.commit()
    finally:
        tt.stop()
    rec_out, rec_err = rec.communicate(timeout=180)
    assert rec.returncode == 0, rec_err
    summary = json.loads(rec_out.strip().splitlines()[-1])
    assert summary["samples"] == n and summary["gaps"] == 0
    return out, summary


def test_recording_has_plain_schemas_valid_messages_and_loop_times(procs, tmp_path):  # noqa: F811
    """A recorded stream with NaN tensions, two samples sharing a t, a fault event with a field of its own."""
    n = 400
    nan_cycles = set(range(150, 160))
    out, summary = record_stream(procs, tmp_path, n, nan_cycles)
    assert summary["scene"]["messages"] == 0  # the status names no rig file

    topics = read(out)
    assert set(topics) == {f"cdpr/{RIG}/{leaf}" for leaf in ("state", "stats", "events")}
    for topic, (sch, msgs) in topics.items():
        assert plain_type_problems(sch) == [], topic
        for _, _, m in msgs:
            assert validate(m, sch) == [], (topic, m)
        logs = [lt for lt, _, _ in msgs]
        assert all(b > a for a, b in zip(logs, logs[1:])), topic
        assert all(lt == pt for lt, pt, _ in msgs)

    # state: log time = the loop's t on one fixed offset (1 ns later for the sample sharing t)
    sch, states = topics[f"cdpr/{RIG}/state"]
    assert [m["cycle"] for _, _, m in states] == list(range(n))
    offset = states[0][0] - round(states[0][2]["t"] * 1e9)
    for lt, _, m in states:
        want = offset + round(m["t"] * 1e9) + (1 if m["cycle"] == 201 else 0)
        assert lt == want, m["cycle"]
    assert states[201][2]["t"] == states[200][2]["t"] and states[201][0] == states[200][0] + 1
    assert sch["properties"]["tau_meas"] == {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
    # a non-finite value is left out and named in `missing`; the others are as sent
    for _, _, m in states:
        if m["cycle"] in nan_cycles:
            assert "tau_meas" not in m and "delta_hat" not in m
            assert sorted(m["missing"]) == ["delta_hat", "tau_meas"]
        else:
            assert "missing" not in m and m["tau_meas"] == [49.0 + m["cycle"] % 7] * 4 and m["delta_hat"] == 0.25

    # stats on the same clock: the t of the window's last sample
    _, stats = topics[f"cdpr/{RIG}/stats"]
    assert stats
    for lt, _, m in stats:
        if "t" in m:
            assert offset + round(m["t"] * 1e9) <= lt <= offset + round(m["t"] * 1e9) + len(stats)

    # events: the fault with its declared field, the undeclared one kept in `extra`; loop time where given
    _, evs = topics[f"cdpr/{RIG}/events"]
    i = next(k for k, (_, _, m) in enumerate(evs) if m["kind"] == "fault")
    fault = (evs[i][0], evs[i][2])
    assert fault[1]["cable"] == 2 and json.loads(fault[1]["extra"]) == {"trigger": "tension"}
    # its loop time, unless an event stamped before it (an event without t logs its wall time, which may come
    # later than this fake stream's t) makes the channel move it to that one's time + 1 ns
    expected = offset + round(0.05 * 1e9)
    if i > 0 and expected <= evs[i - 1][0]:
        expected = evs[i - 1][0] + 1
    assert fault[0] == expected, [(lt, m["kind"]) for lt, _, m in evs[: i + 1]]
    change = next(m for _, _, m in evs if m["kind"] == "state")
    assert change["message"] == "armed -> running" and change["cycle"] == 100
    assert any(m["kind"] == "telemetry_end" and m["last_seq"] == n - 1 for _, _, m in evs)

    # `cdpr-rt plot`'s reader: a field left out reads as NaN of the vector's width
    series = load_series(out)
    assert series["tau_meas"].shape == (n, 4)
    assert np.isnan(series["tau_meas"][150]).all() and np.isnan(series["delta_hat"][150])
    assert series["tau_meas"][149] == pytest.approx([49.0 + 149 % 7] * 4)


def test_scene_has_one_entity_per_cable_at_the_loop_pose(procs, tmp_path):  # noqa: F811
    """The rig file the status names gives the scene: at 20 Hz of sample time, one SceneUpdate with one line per
    cable from its anchor to its attachment point at the sample's pose, coloured by tension (grey without a
    reading), and a FrameTransform of the pose; both schemas plain and every message valid."""
    path = CONFIG / "sim_planar4.toml"
    rig = load_rig(path)
    n = 400
    out, summary = record_stream(
        procs, tmp_path, n, nan_cycles={150}, rig_name=rig.name, config={"rig": rig.name, "source": str(path)}
    )
    assert summary["scene"]["from"] == str(path)
    topics = read(out)
    for topic, (sch, msgs) in topics.items():
        assert plain_type_problems(sch) == [], topic
        assert all(validate(m, sch) == [] for _, _, m in msgs), topic
        logs = [lt for lt, _, _ in msgs]
        assert all(b > a for a, b in zip(logs, logs[1:])), topic
    _, states = topics[f"cdpr/{rig.name}/state"]
    sch, scenes = topics[f"cdpr/{rig.name}/scene"]
    tsch, tfs = topics[f"cdpr/{rig.name}/tf"]
    assert sch["title"] == "foxglove.SceneUpdate" and tsch["title"] == "foxglove.FrameTransform"
    # t = k ms, 0..399 ms: a scene at the first sample of each 50 ms, on that sample's log time
    cycles = list(range(0, n, 50))
    assert len(scenes) == len(tfs) == len(cycles) == summary["scene"]["messages"]
    A, B = rig.geometry.A, rig.geometry.B
    t_min, t_max = rig.tension["t_min"], rig.tension["t_max"]
    for k, (lt, _, sc), (tlt, _, tf) in zip(cycles, scenes, tfs):
        assert lt == tlt == states[k][0]
        q = states[k][2]["q"]
        c, s_ = np.cos(q[2]), np.sin(q[2])
        Bw = B @ np.array([[c, -s_], [s_, c]]).T + np.array(q[:2])
        ids = [e["id"] for e in sc["entities"]]
        assert sorted(i for i in ids if i.startswith("cable_")) == [f"cable_{i}" for i in range(rig.n)]
        assert len(ids) == len(set(ids))
        for i in range(rig.n):
            (line,) = next(e for e in sc["entities"] if e["id"] == f"cable_{i}")["lines"]
            p0, p1 = ([p["x"], p["y"], p["z"]] for p in line["points"])
            assert p0 == pytest.approx([*A[i], 0.0]) and p1 == pytest.approx([*Bw[i], 0.0], abs=1e-12)
            col = line["color"]
            if k == 150 and i == 2:  # no reading: grey
                assert col["r"] == col["g"] == col["b"]
            else:
                u = (49.0 + k % 7 - t_min) / (t_max - t_min)
                assert col["r"] == pytest.approx(u) and col["b"] == pytest.approx(1 - u)
        tr, rot = tf["translation"], tf["rotation"]
        assert [tr["x"], tr["y"], tr["z"]] == pytest.approx([q[0], q[1], 0.0])
        assert [rot["z"], rot["w"]] == pytest.approx([np.sin(q[2] / 2), np.cos(q[2] / 2)])
        assert tf["child_frame_id"] == "end_effector" and tf["parent_frame_id"] == "world"


@pytest.mark.slow
def test_simulated_run_recording_opens_in_foxglove(procs, tmp_path):  # noqa: F811
    """A lockstep closed-loop run on the simulated robot (the `cdpr-rt run` telemetry path, every sample),
    recorded by `cdpr-rt record`: every channel plain-typed and valid, log times the loop's t on one offset and
    strictly increasing, one scene entity per cable at the loop's own pose and tensions."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run.mcap"
    with hil(tmp_path, lockstep=True, mutate=telemetry_rig(ep)) as (rt, _sim):
        tele = _start_telemetry(rt.rig, rt, argparse.Namespace(telemetry_port=None))
        try:
            rec = procs.start("record", "--connect", ep, "--out", out, "--until-end", "--wait", 60)
            rec.wait_subscribed()
            assert tele.wait_for_subscribers(60) and tele.wait_for_subscribers(60, "events"), "nobody subscribed"
            res = rt.run(1.0)
        finally:
            tele.stop()
        rec_out, rec_err = rec.communicate(timeout=60)
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    assert rec.returncode == 0, rec_err[-2000:]
    summary = json.loads(rec_out.strip().splitlines()[-1])
    n = res["cycles"]
    assert summary["samples"] == n and summary["gaps"] == 0 and summary["scene"]["from"] == str(rt.rig.source)
    name = rt.rig.name
    topics = read(out)
    assert set(topics) == {f"cdpr/{name}/{leaf}" for leaf in ("state", "stats", "events", "scene", "tf")}
    for topic, (sch, msgs) in topics.items():
        assert plain_type_problems(sch) == [], topic
        assert all(validate(m, sch) == [] for _, _, m in msgs), topic
        logs = [lt for lt, _, _ in msgs]
        assert all(b > a for a, b in zip(logs, logs[1:])), topic
    _, states = topics[f"cdpr/{name}/state"]
    assert [m["cycle"] for _, _, m in states] == list(range(n))
    offset = states[0][0] - round(states[0][2]["t"] * 1e9)
    assert all(lt == offset + round(m["t"] * 1e9) for lt, _, m in states)  # lockstep: distinct t, no bump
    # 20 Hz of sample time: one scene per 50 ms of the run, on the log time of its state sample
    _, scenes = topics[f"cdpr/{name}/scene"]
    by_time = {lt: m for lt, _, m in states}
    assert len(scenes) == pytest.approx(n * rt.T / 0.05, abs=1)
    g, tension = rt.rig.geometry, rt.rig.tension
    for lt, _, sc in scenes:
        d = by_time[lt]
        cables = [e for e in sc["entities"] if e["id"].startswith("cable_")]
        assert [e["id"] for e in cables] == [f"cable_{i}" for i in range(g.n)]
        Bw, _ = g.attachments_world(np.array(d["q"]))
        for i, e in enumerate(cables):
            (line,) = e["lines"]
            p1 = line["points"][1]
            assert [p1["x"], p1["y"]] == pytest.approx(Bw[i].tolist(), abs=1e-12)
            u = np.clip((d["tau_meas"][i] - tension["t_min"]) / (tension["t_max"] - tension["t_min"]), 0, 1)
            assert line["color"]["r"] == pytest.approx(u)


@pytest.mark.parametrize("hz", ["-1", "nan", "fast"])
def test_record_refuses_a_bad_scene_rate(hz, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["record", "--connect", "tcp/127.0.0.1:7447", "--out", str(tmp_path / "x.mcap"), "--scene-hz", hz])
    assert exc.value.code == 2 and "rate in Hz" in capsys.readouterr().err
