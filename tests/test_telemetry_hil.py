"""Telemetry on the real loop: the controller (this process) against the simulated robot over sim_bus, watched
and recorded over loopback Zenoh by the `cdpr-rt monitor` / `record` / `plot` CLIs as a rig engineer runs them.

Every Zenoh session uses an explicit tcp/127.0.0.1 endpoint on a free port with scouting off. Every process
started here (hub, simulated robot, CLI subprocesses) is stopped by PID in a finally block, also on failure.
No assertion is on wall-clock time; the realtime runs only get generous sanity bounds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from cdpr_rt.config import load_rig  # noqa: E402
from cdpr_rt.control.trajectory import SplineTrajectory, check_trajectory  # noqa: E402
from cdpr_rt.runtime.cycle import HoldTrajectory  # noqa: E402
from cdpr_rt.runtime.loop import Runtime  # noqa: E402
from cdpr_rt.runtime.runner import _start_telemetry  # noqa: E402
from cdpr_rt.safety.supervisor import State  # noqa: E402
from cdpr_rt.telemetry import schema as wire  # noqa: E402
from cdpr_rt.telemetry.command import CommandChannel  # noqa: E402
from cdpr_rt.telemetry.decode import Decoder  # noqa: E402
from cdpr_rt.telemetry.publisher import EventQueue, TelemetryThread, _matching  # noqa: E402
from cdpr_rt.telemetry.zenoh_session import make_config, open_session  # noqa: E402
from drivers.vision import BODY, MAGIC, encode_pose, zenoh_key  # noqa: E402
from sim_bus.rig import simulated_rig  # noqa: E402
from tests.conftest import CONFIG, ROOT, CliProc, run_in_thread  # noqa: E402

RIG = CONFIG / "sim_planar4.toml"
STATE_NAMES = [s.name.lower() for s in State]
pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- processes ------------------------------------------------------------------------------------------------
@pytest.fixture
def procs(tmp_path):
    started = []

    def start(*args):
        p = CliProc(args, tmp_path, len(started))
        started.append(p)
        return p

    try:
        yield start
    finally:
        for p in started:
            p.kill()


def hil(
    tmp_path,
    *,
    lockstep: bool,
    ideal: bool = True,
    mutate=None,
    robot_extra=(),
    vision_port=None,
    before_robot=None,
    **runtime_kw,
):
    """Hub + simulated robot (child processes) + a configured Runtime on them; everything stopped on exit
    (sim_bus.rig.simulated_rig, whose docstring says what ``before_robot`` is for)."""
    rig = load_rig(RIG)
    rig.raw.pop("telemetry", None)
    if mutate:
        mutate(rig)
    return simulated_rig(
        RIG,
        rig,
        make_runtime=Runtime,
        lockstep=lockstep,
        ideal=ideal,
        workdir=tmp_path,
        before_robot=before_robot,
        robot_extra=robot_extra,
        vision_port=vision_port,
        **runtime_kw,
    )


def join(rt, th, box, timeout=600.0):
    th.join(timeout)
    if th.is_alive():
        rt.request_stop("test: loop did not finish")
        th.join(30.0)
        raise AssertionError("the loop did not finish")
    if "error" in box:
        raise box["error"]
    return box["result"]


def wait_for(cond, timeout=30.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


def wait_running(rt, box=None, timeout=60.0, allow_fault=False):
    """Until the rig runs (True); with ``allow_fault``, False if it faulted first (a real-time run on a loaded
    machine), else that is an error."""

    def running():
        if box is not None and "error" in box:
            raise box["error"]
        sup = getattr(rt, "supervisor", None)
        if allow_fault and sup is not None and sup.state == State.FAULT:
            return True
        if sup is not None and sup.state in (State.FAULT, State.STOPPED):
            raise AssertionError(f"the rig ended before running: {sup.fault}")
        return sup is not None and sup.state == State.RUNNING

    wait_for(running, timeout, "the running state")
    return rt.supervisor.state == State.RUNNING


def read_mcap(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        r = make_reader(fh)
        msgs = {}
        for _schema, channel, message in r.iter_messages():
            msgs.setdefault(channel.topic.rsplit("/", 1)[-1], []).append(json.loads(message.data))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return msgs, meta


def get(session, key, payload, timeout=1.0):
    """Zenoh query: (ok replies as dicts, error replies as dicts)."""
    ok, err = [], []
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            ok.append(json.loads(r.ok.payload.to_bytes()))
        else:
            err.append(json.loads(r.err.payload.to_bytes()))
    return ok, err


def telemetry_rig(ep):
    """[telemetry] of the rig file, on a free loopback port and publishing every sample."""

    def mutate(rig):
        rig.raw["telemetry"] = {"listen": [ep], "state_hz": 0.0, "stats_hz": 10.0}

    return mutate


def cycle_of(rt, series_t, run_t0):
    """Lockstep: the cycle a runtime series entry was logged in (t_run = k T - run_t0)."""
    return np.rint((np.asarray(series_t) + run_t0) / rt.T).astype(int)


# ---- 1. a run watched, recorded, plotted ----------------------------------------------------------------------
def test_hil_run_is_monitored_recorded_and_plotted(tmp_path, procs):
    """Lockstep run with telemetry on (the `cdpr-rt run` path, every sample): the recorder has every sample the
    publisher sent, each identical to what the loop computed; the monitor's JSON lines are those samples; the
    events carry the supervisor's state changes; `cdpr-rt plot` makes the figures."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run.mcap"
    with hil(tmp_path, lockstep=True, mutate=telemetry_rig(ep)) as (rt, sim):
        tele = _start_telemetry(rt.rig, rt, argparse.Namespace(telemetry_port=None))
        try:
            # both subscribed before the run: the publisher's matching status says only that *some* subscriber
            # matched (the run could start with the monitor matched and the recorder not yet, samples missing)
            rec = procs("record", "--connect", ep, "--out", out, "--until-end", "--wait", 60)
            mon = procs("monitor", "--connect", ep, "--json", "--count", 2000, "--timeout", 120)
            rec.wait_subscribed()
            mon.wait_subscribed()
            assert tele.wait_for_subscribers(60) and tele.wait_for_subscribers(60, "events"), "nobody subscribed"
            res = rt.run(2.0)
        finally:
            tele.stop()
        rec_out, rec_err = rec.communicate(timeout=60)
        mon_out, mon_err = mon.communicate(timeout=60)
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    assert rec.returncode == 0, rec_err[-2000:]
    assert mon.returncode == 0, mon_err[-2000:]
    assert tele.error is None
    n = res["cycles"]
    c = tele.counters()
    print(
        f"\nHIL run: {n} cycles, sent {c['sent']}, ring dropped {c['ring_dropped']}, "
        f"events {c['events_sent']}, stats {c['stats_sent']}"
    )

    # the publisher sent every cycle's sample, nothing dropped or decimated
    assert rt.ring.pushed == n == c["sent"] == c["seq"] == c["drained"]
    assert c["dropped"] == 0 and c["decimated"] == 0 and c["put_errors"] == 0

    # the recording: every sample sent, consecutive seq and cycles, values as the loop computed them
    summary = json.loads(rec_out.strip().splitlines()[-1])
    assert summary["samples"] == n and summary["gaps"] == 0 and summary["malformed"] == 0
    assert summary["first_seq"] == 0 and summary["last_seq"] == n - 1
    assert summary["end"]["sent"] == n and summary["end"]["dropped"] == 0
    msgs, meta = read_mcap(out)
    states = msgs["state"]
    assert [d["seq"] for d in states] == list(range(n))
    assert [d["cycle"] for d in states] == list(range(n))  # lockstep: one cycle per period
    assert all(d["t"] == d["cycle"] * rt.T for d in states)  # the loop's lockstep clock, bit for bit
    assert all(d["state_name"] == STATE_NAMES[d["state"]] for d in states)
    # the loop's own per-cycle compute times (float32 both sides)
    assert np.array_equal(np.array([d["cycle_us"] for d in states], np.float32), rt.stats.compute_us[:n])
    # the loop's logged series (every 10th running cycle): the same numbers in the recording
    s = rt.series
    ks = cycle_of(rt, s["t"], res["run_t0"])
    assert len(ks) > 150 and np.all(np.diff(ks) == rt.record_every)
    for i, k in enumerate(ks):
        d = states[k]
        assert d["state_name"] in ("running", "stopping")  # the last one may be the cycle that stopped
        for name in ("q", "q_des", "tau_meas", "tau_des", "theta_hat"):
            assert d[name] == s[name][i].tolist(), (name, k)
        assert d["delta_hat"] == s["delta_hat"][i]
        assert d["e_norm"] == pytest.approx(s["e_norm"][i], rel=1e-12, abs=1e-15)
    assert meta["cdpr_rt.telemetry_schema." + str(tele.schema_id)]

    # state changes: the supervisor's own (pushed by the loop) and the ones seen in the samples
    sup_changes = [m for (_t, kind, m) in res["events"] if kind == "state"]
    assert [m.split(":")[0] for m in sup_changes] == [
        "configured -> arming",
        "arming -> running",
        "running -> stopping",
        "stopping -> stopped",
    ]
    evs = msgs["events"]
    assert [e["message"] for e in evs if e["kind"] == "state" and "cycle" not in e] == sup_changes
    seen = [(e["previous"], e["state"], e["cycle"]) for e in evs if e["kind"] == "state" and "cycle" in e]
    changes = [k for k in range(1, n) if states[k]["state"] != states[k - 1]["state"]]
    assert seen == [(states[k - 1]["state_name"], states[k]["state_name"], k) for k in changes]
    assert [x[:2] for x in seen] == [("arming", "running"), ("running", "stopping"), ("stopping", "stopped")]
    assert evs[-1]["kind"] == "telemetry_end" and evs[-1]["last_seq"] == n - 1  # telemetry_start: before it subscribed
    assert len(msgs["stats"]) >= 1

    # the monitor: 2000 consecutive samples, each the recorded one
    lines = [json.loads(x) for x in mon_out.strip().splitlines()]
    assert len(lines) == 2000
    s0 = lines[0]["seq"]
    assert [x["seq"] for x in lines] == list(range(s0, s0 + 2000))
    assert all(b["cycle"] > a["cycle"] for a, b in zip(lines, lines[1:]))
    assert {x["state_name"] for x in lines} <= set(STATE_NAMES) and "running" in {x["state_name"] for x in lines}
    for x in lines:
        assert x.pop("rx_malformed") == 0
        assert x == states[x["seq"]]

    # figures from the recording
    figs = tmp_path / "figs"
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "plot", str(out), "--out", str(figs)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    files = [x for x in p.stdout.split() if x.endswith(".png")]
    assert files and all(os.path.getsize(f) > 5000 for f in files)
    assert sorted(os.path.basename(f) for f in files) == sorted(x.name for x in figs.glob("*.png"))


# ---- 2. a slow subscriber -------------------------------------------------------------------------------------
def small_buffers(cfg, which):
    """A slow link that holds little: 16 kB TCP socket buffers (no autotuning; loopback TCP otherwise buffers
    megabytes), 4 kB Zenoh batches, one batch in the data-priority transmit queue (default 4 x 64 kB).

    With Zenoh's default queue nothing need be lost: 3 s of samples (3000 x 309 B) fit, just, in what the queue
    and the socket buffers hold while the consumer sleeps. Here they hold ~70 kB, about 230 samples, so a
    consumer that takes 20 ms per message during the 3 s of trajectory must lose most of them."""
    cfg.insert_json5(f"transport/link/tcp/{which}", "16384")
    cfg.insert_json5("transport/link/tx/batch_size", "4096")
    cfg.insert_json5("transport/link/tx/queue/size/data", "1")
    return cfg


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_slow_subscriber_drops_are_counted_and_the_loop_keeps_its_period(tmp_path, lockstep, request):
    """A subscriber whose callback sleeps 20 ms per sample on Zenoh's network thread while the trajectory runs,
    behind a slow link: Zenoh drops (congestion control DROP), every sample is either received or counted (gaps,
    loss after the last one received, ring/put drops), and the loop runs as without it.

    Lockstep (the loop's behaviour, no clock): no fault, every cycle of arming, trajectory and stop sequence run,
    none missed, and the subscriber lost samples. Real time: the same accounting, which no load can break; a
    loaded machine may trip a timing trigger of its own (the run must then have ended safely), and the loop's
    timing under telemetry is bench/loop_telemetry.py's."""
    if not lockstep:
        request.getfixturevalue("realtime_machine")
    ep = f"tcp/127.0.0.1:{free_port()}"
    duration = 3.0
    slow = threading.Event()
    lock = threading.Lock()
    dec = Decoder()
    end_event = {}
    slow_calls = [0]
    box = {"subs": []}

    def on_state(sample):
        if slow.is_set():
            slow_calls[0] += 1
            time.sleep(0.02)  # a stalled consumer: nothing more is read from the link meanwhile
        with lock:
            dec.decode(sample.payload)

    def on_event(sample):
        ev = json.loads(sample.payload.to_bytes())
        if ev["kind"] == "telemetry_end":
            end_event.update(ev)

    def setup(rt):
        name = rt.rig.name
        tele = box["tele"] = TelemetryThread(
            rt.ring,
            name,
            small_buffers(make_config(listen=[ep]), "so_sndbuf"),
            {"state_hz": 0},
            state_names=STATE_NAMES,
        )
        tele.start()
        rt.events = tele.events
        s = box["session"] = open_session(config=small_buffers(make_config(connect=[ep]), "so_rcvbuf"))
        for r in s.get(wire.key(name, "schema"), timeout=10):
            assert dec.set_schema(r.ok.payload.to_bytes())
        # indirect=False: the callback runs on Zenoh's network thread (zenoh-python's default runs callbacks on a
        # Python thread behind an unbounded queue, which never slows the link down)
        box["subs"].append(
            s.declare_subscriber(wire.key(name, "state"), zenoh.handlers.Callback(on_state, indirect=False))
        )
        box["subs"].append(s.declare_subscriber(wire.key(name, "events"), on_event))
        assert tele.wait_for_subscribers(30) and tele.wait_for_subscribers(30, "events")

    try:
        with hil(tmp_path, lockstep=lockstep, ideal=False, before_robot=setup) as (rt, sim):
            tele = box["tele"]
            th, run = run_in_thread(rt, duration, sim)
            # (the timeouts bound a hang only: lockstep on a loaded machine waits for the scheduler every cycle)
            ran = wait_running(rt, run, allow_fault=not lockstep, timeout=300.0)
            slow.set()  # slow while the trajectory runs, fast again when it stops
            wait_for(lambda: rt.supervisor.state != State.RUNNING, 600, "the end of the trajectory")
            slow.clear()
            res = join(rt, th, run)
    finally:
        slow.clear()
        if "tele" in box:
            box["tele"].stop()
        try:
            # telemetry_end comes after every state message on the same link: once it is here, what has not
            # arrived was lost. It is itself published with congestion control DROP, so it may be lost too:
            # then wait until nothing more arrives (the publisher's session is closed by now).
            if "tele" in box:
                try:
                    wait_for(lambda: bool(end_event) or dec.next_seq == box["tele"].seq, 20, "telemetry_end")
                except AssertionError:
                    last = [-1]

                    def quiet():
                        with lock:
                            n, last[0] = last[0], dec.received
                        return n == last[0]

                    for _ in range(60):
                        if quiet():
                            break
                        time.sleep(1.0)
        finally:
            for sub in box["subs"]:
                sub.undeclare()
            if "session" in box:
                box["session"].close()
    c = tele.counters()
    with lock:
        received, gaps, nxt = dec.received, dec.gaps, dec.next_seq
    trailing = c["seq"] - nxt
    print(
        f"\nslow subscriber: cycles {res['cycles']}, sent {c['sent']}, received {received} "
        f"({slow_calls[0]} while slow), gaps {gaps}, lost after the last one {trailing}, ring dropped "
        f"{c['ring_dropped']}, telemetry_end {'received' if end_event else 'lost'}, miss ratio "
        f"{res['deadline_miss_ratio']:.4f}, cycle p99 {res['stats']['cycle_p99_us']} us"
    )
    sf = rt.safety
    if lockstep or not res["faults"]:
        assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    else:
        # a loaded machine stalled the real-time stand-ins: the run still went to the safe state
        assert res["state"] == "fault" and res["faults"][0]["trigger"] in (
            "loadcell_timeout",
            "drive_timeout",
            "vision_timeout",
            "overruns",
            "tension_low",
            "tracking_error",
            "saturation",
            "workspace",
        ), res["faults"]
        assert res["t_end"] - res["faults"][0]["t"] >= sf.hold_time + (0.0 if rt.brakes else sf.ramp_time) - 2 * rt.T
    if lockstep:
        # the loop: the whole sequence ran, one cycle per period of rig time, none missed
        # (winches with brakes: disabled at the end of the hold, no ramp)
        periods = (sf.arm_ramp_time + duration + sf.stop_hold_time + (0.0 if rt.brakes else sf.ramp_time)) / rt.T
        assert 0.9 * periods <= res["cycles"] <= 1.1 * periods
        assert res["deadline_miss_ratio"] == 0.0
    # every sample accounted for: pushed = drained + ring drops; drained = seq = sent + put errors;
    # seq = received + gaps + lost after the last one received
    assert rt.ring.pushed == res["cycles"] == c["ring_pushed"]
    assert c["ring_pushed"] == c["drained"] + c["ring_dropped"] and c["ring_queued"] == 0
    assert c["drained"] == c["seq"] == c["sent"] + c["put_errors"] and c["decimated"] == 0
    if end_event:  # what the publisher said at the end is what it counted
        assert end_event["last_seq"] == c["seq"] - 1 and end_event["sent"] == c["sent"]
        assert end_event["dropped"] == c["dropped"]
    assert trailing >= 0 and received + gaps + trailing == c["seq"]
    if lockstep or ran:
        assert slow_calls[0] > 0 and gaps > 0 and received < c["sent"], "the slow subscriber lost nothing"
    assert dec.counters.malformed == 0


# ---- 3. malformed input on every key the program reads -------------------------------------------------------
def _vision_garbage(rig_name):
    good = encode_pose(1, time.monotonic(), [0.1, 0.55, 0.0])

    def with_crc(body):
        return body + struct.pack("<I", zlib.crc32(body))

    nan_pose = with_crc(BODY.pack(MAGIC, 1, 3, 1, 2, time.monotonic(), math.nan, 0.55, 0, 0, 0, 0))
    return [
        b"",
        b"\x00",
        good[:-1],
        good + b"\x00",
        b"XXXX" + good[4:],
        good[:4] + b"\x09" + good[5:],
        good[:-4] + b"\x00\x00\x00\x00",
        with_crc(BODY.pack(MAGIC, 1, 5, 1, 3, 0.0, *[0.0] * 6)),
        nan_pose,
        encode_pose(4, time.monotonic(), [0.1, 0.55, 0.0, 0, 0, 0], dof=6),
        b"\xff" * 72,
        json.dumps({"pose": [9, 9, 9]}).encode(),
    ]


def test_malformed_messages_on_the_vision_and_telemetry_keys_are_dropped_and_counted(tmp_path, procs):
    """[vision] transport = "zenoh" (the simulated robot publishes its poses on the runtime's session): garbage on
    cdpr/<rig>/vision/pose is dropped and counted by the mailbox and never reaches the estimator; garbage on the
    state/stats/events/schema keys is counted by the monitor and the recorder, which keep every real sample."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"

    def zenoh_vision(rig):
        rig.raw["vision"]["transport"] = "zenoh"

    session = open_session(listen=[ep])
    attacker = None
    out = tmp_path / "m.mcap"
    try:
        # lockstep (no wall-clock timeouts on this shared machine); the poses still arrive asynchronously
        with hil(
            tmp_path,
            lockstep=True,
            ideal=False,
            mutate=zenoh_vision,
            zenoh_session=session,
            vision_port=0,
            robot_extra=["--zenoh-connect", ep],
        ) as (rt, sim):
            name = rt.rig.name
            tele = TelemetryThread(
                rt.ring, name, rates={"state_hz": 0}, session=session, events=EventQueue(), state_names=STATE_NAMES
            )
            tele.start()
            rt.events = tele.events
            try:
                rec = procs("record", "--connect", ep, "--out", out, "--until-end", "--wait", 60)
                mon = procs("monitor", "--connect", ep, "--rig", name, "--json")
                rec.wait_subscribed()  # both, not just one of them (else the other misses the first samples)
                mon.wait_subscribed()
                assert tele.wait_for_subscribers(60) and tele.wait_for_subscribers(60, "events")
                attacker = open_session(connect=[ep])
                vis_pub = attacker.declare_publisher(zenoh_key(name))
                wait_for(lambda: _matching(vis_pub), 30, "the runtime's vision subscriber")
                th, box = run_in_thread(rt, 2.0)
                wait_running(rt, box)
                wait_for(lambda: rt.mailbox.counters["accepted"] > 100, 30, "vision poses over Zenoh")
                garbage = _vision_garbage(name)
                for g in garbage:
                    vis_pub.put(g)
                good = wire.encode_records(tele.schema_id, 0, np.zeros(1, rt.ring.dtype))
                tel_garbage = {
                    "state": [
                        b"",
                        b"CR",
                        b"XX" + good[2:],
                        good[:-3],
                        wire.encode_records(tele.schema_id ^ 5, 0, np.zeros(1, rt.ring.dtype)),
                    ],
                    "stats": [b"\xff\x00", b"[1, 2]"],
                    "events": [b"null", b"{bad json"],
                    "schema": [b"{}", b"\x00" * 10],
                }
                for leaf, payloads in tel_garbage.items():  # from the rig's session: in order with the data
                    for p in payloads:
                        session.put(wire.key(name, leaf), p)
                wait_for(lambda: rt.mailbox.counters["malformed"] >= len(garbage), 30, "the vision garbage")
                res = join(rt, th, box)
            finally:
                tele.stop()
            rec_out, rec_err = rec.communicate(timeout=60)
            mon.interrupt()  # Ctrl-C after the run
            mon_out, mon_err = mon.communicate(timeout=60)
    finally:
        if attacker is not None:
            attacker.close()
        session.close()
    vc = res["counters"]["vision"]
    print(f"\nzenoh vision: {vc}; |e| {rt.series['e_norm'][0]:.4f} -> {rt.series['e_norm'][-1]:.4f} m")
    # vision: every garbage packet dropped and counted, the real feed accepted throughout, the robot tracked
    assert vc["malformed"] == len(garbage)
    assert vc["accepted"] > 0.5 * 200 * (res["t_end"] - res["run_t0"])
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    # nothing but the real poses reached the estimator, none of them an outlier; the robot tracked as usual
    # (the rig's circle starts 0.16 m from the arming pose and the error comes down from there)
    est = res["counters"]["estimator"]
    assert est["frames"] + est["out_of_order"] <= vc["accepted"] and est["rejected"] == 0, est
    e = rt.series["e_norm"]
    assert float(np.max(e)) < 0.25 and e[-1] < 0.8 * e[0]
    # monitor and recorder: garbage counted by reason, every real sample kept, exit 0
    assert rec.returncode == 0, rec_err[-2000:]
    assert mon.returncode == 0, mon_err[-2000:]
    summary = json.loads(rec_out.strip().splitlines()[-1])
    cnt = summary["counters"]
    n_garbage = sum(len(v) for v in tel_garbage.values())
    # Zenoh's DROP congestion control may lose a burst on a loaded machine: every loss is counted (seq gaps,
    # or missing after the last one received); the every-sample property is test_hil_run_is_monitored...'s
    # (or lost before the first one received: the recorder was subscribed before the run started)
    head = summary["first_seq"] if summary["first_seq"] is not None else 0
    tail = tele.sent - 1 - (summary["last_seq"] if summary["last_seq"] is not None else -1)
    assert tele.sent == res["cycles"]
    assert head + summary["samples"] + summary["gaps"] + tail == tele.sent, (head, summary, tail, tele.sent)
    assert summary["samples"] > 0.9 * tele.sent
    assert summary["malformed"] == n_garbage, cnt
    for reason in (
        "short",
        "magic",
        "length",
        "schema_id",
        "schema",
        "stats.json",
        "stats.type",
        "events.json",
        "events.type",
    ):
        assert cnt.get(f"malformed.{reason}", 0) >= 1, (reason, cnt)
    msgs, _ = read_mcap(out)
    seqs = [d["seq"] for d in msgs["state"]]
    assert seqs == sorted(set(seqs)) and len(seqs) == summary["samples"]
    lines = [json.loads(x) for x in mon_out.strip().splitlines()]
    msum = json.loads(mon_err.strip().splitlines()[-1])["monitor_summary"]
    assert msum["malformed"] == n_garbage
    assert len(lines) == msum["received"] > 0.5 * res["cycles"]
    mseq = [x["seq"] for x in lines]
    assert mseq == sorted(set(mseq)) and len(mseq) + msum["gaps"] == mseq[-1] - mseq[0] + 1
    assert lines[-1]["rx_malformed"] == n_garbage


def _requests(session, name, q0):
    """Every command key, disabled channel: start, stop, a valid trajectory, garbage; none may get a reply."""
    traj = {"poses": [{"t": 0.0, "q": list(q0)}, {"t": 1.0, "q": [q0[0] + 0.05, q0[1], 0.0]}]}
    replies = []
    for kind, payload in [
        ("start", b"{}"),
        ("trajectory", json.dumps(traj).encode()),
        ("stop", b"{}"),
        ("start", b"\xff{not json"),
        ("**", b'{"reason": "x"}'),
    ]:
        replies.append(get(session, f"cdpr/{name}/cmd/{kind}", payload, timeout=0.3))
    for kind in ("start", "trajectory", "stop"):
        session.put(f"cdpr/{name}/cmd/{kind}", b"{}")
    return replies


def _lockstep_run(tmp_path, requests: bool):
    ep = f"tcp/127.0.0.1:{free_port()}"
    commands = CommandChannel(enabled=False, dof=3)
    with hil(tmp_path, lockstep=True, commands=commands) as (rt, sim):
        assert rt.commands is None  # the loop never polls a disabled channel
        tele = TelemetryThread(
            rt.ring, rt.rig.name, {"listen": [ep]}, {"state_hz": 0}, commands=commands, state_names=STATE_NAMES
        )
        tele.start()
        rt.events = tele.events
        s = open_session(connect=[ep])
        try:
            wait_for(lambda: bool(get(s, wire.key(rt.rig.name, "status"), None)[0]), 30, "the status reply")
            th, box = run_in_thread(rt, 3.0)
            states, replies = [], []
            if requests:
                wait_running(rt, box)
                states.append(rt.supervisor.state)
                replies = _requests(s, rt.rig.name, rt.rig.trajectory["q0"])
                states.append(rt.supervisor.state)
            res = join(rt, th, box)
        finally:
            s.close()
            tele.stop()
    return res, rt.series, states, replies, commands


def test_command_channel_off_requests_get_no_reply_and_change_nothing(tmp_path):
    """Two lockstep runs of the configured trajectory, the second with start / trajectory / stop requests (and
    garbage) on cdpr/<rig>/cmd/* while it runs: no reply at all, and the runs are identical bit for bit."""
    res0, ser0, _, _, _ = _lockstep_run(tmp_path / "a", requests=False)
    res1, ser1, states, replies, commands = _lockstep_run(tmp_path / "b", requests=True)
    assert states == [State.RUNNING, State.RUNNING]  # the requests were made while it ran
    assert all(ok == [] and err == [] for ok, err in replies), replies
    assert commands.accepted == commands.rejected == commands.malformed == 0 and commands.pending() == 0
    for r in (res0, res1):
        assert r["faults"] == [] and r["state"] == "stopped"
    assert res1["cycles"] == res0["cycles"] and res1["events"] == res0["events"]
    assert res1["rms_e_10_30"] == res0["rms_e_10_30"] and res1["tau_max"] == res0["tau_max"]
    assert set(ser1) == set(ser0)
    for k in ser0:
        assert np.array_equal(ser1[k], ser0[k]), k  # the error series too, bit for bit
    assert len(ser0["e_norm"]) > 250


@pytest.mark.parametrize(
    "hold_cycles",
    [
        0,
        500,
    ],
    ids=["start_soon", "start_after_0.5s_hold"],
)
def test_command_channel_on_holds_refuses_bad_input_and_runs_the_uploaded_trajectory(tmp_path, hold_cycles):
    """Command channel on: after arming the robot holds its pose until a valid start; malformed requests and a
    trajectory leaving the workspace are refused (naming the first bad sample) and change nothing; the uploaded
    valid trajectory is the one run."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    commands = CommandChannel(enabled=True, dof=3)
    with hil(tmp_path, lockstep=True, commands=commands, record_every=1) as (rt, sim):
        commands.validator = rt.validate_trajectory
        name = rt.rig.name
        tele = TelemetryThread(
            rt.ring, name, {"listen": [ep]}, {"state_hz": 0}, commands=commands, state_names=STATE_NAMES
        )
        tele.start()
        rt.events = tele.events
        s = open_session(connect=[ep])
        th = None
        try:
            wait_for(lambda: bool(get(s, wire.key(name, "status"), None)[0]), 30, "the status reply")
            th, box = run_in_thread(rt, None)
            wait_running(rt, box)
            assert rt.holding and isinstance(rt.controller.trajectory, HoldTrajectory)
            hold_q = rt.controller.trajectory.q.copy()
            q0 = [float(x) for x in hold_q]
            key = f"cdpr/{name}/cmd/"

            # malformed: refused with an error reply each, counted, nothing queued
            bad = [
                ("start", b"\xff{"),
                ("start", b"[1]"),
                ("start", b'{"go": true}'),
                ("stop", b'{"reason": 5}'),
                ("trajectory", b"{}"),
                ("trajectory", b'{"poses": []}'),
                ("trajectory", json.dumps({"poses": [{"t": 0, "q": q0}, {"t": 0, "q": q0}]}).encode()),
                ("trajectory", json.dumps({"poses": [{"t": 0, "q": q0[:2]}, {"t": 1, "q": q0[:2]}]}).encode()),
                ("trajectory", b'{"poses": [{"t": 0, "q": [NaN, 0, 0]}]}'),
            ]
            for kind, payload in bad:
                ok, err = get(s, key + kind, payload)
                assert ok == [] and len(err) == 1 and err[0]["ok"] is False and err[0]["error"], (kind, payload)
            assert commands.malformed == len(bad) and commands.accepted == 0 and commands.pending() == 0

            # a trajectory leaving the workspace: refused, naming the first bad sample
            t_out = [0.0, 4.0, 8.0]
            q_out = [q0, [0.4, q0[1], 0.0], [0.9, q0[1], 0.0]]  # the frame's anchors are at x = +-0.7
            ok, err = get(
                s,
                key + "trajectory",
                json.dumps({"poses": [{"t": t, "q": q} for t, q in zip(t_out, q_out)]}).encode(),
                timeout=10,
            )
            rep = check_trajectory(rt.rig, SplineTrajectory(t_out, q_out), duration=8.0, dt=0.01)
            assert not rep.ok and 0 < rep.first_bad < rep.samples - 1
            assert ok == [] and len(err) == 1
            assert f"refused at sample {rep.first_bad} (t = {rep.t_bad:.3f} s)" in err[0]["error"]
            assert "no tensions" in err[0]["error"]
            assert commands.rejected == 1 and commands.pending() == 0
            h = rt.heartbeat  # let it hold a while after all that
            wait_for(lambda: rt.heartbeat >= h + hold_cycles, 60, f"{hold_cycles} more cycles")
            assert rt.holding and rt.pending_trajectory is None

            # a valid trajectory: accepted, queued; the robot still holds until start
            t_ok = [0.0, 1.0, 2.0]
            q_ok = [q0, [q0[0] + 0.04, q0[1] + 0.02, 0.0], [q0[0] + 0.08, q0[1], 0.0]]
            ok, err = get(
                s,
                key + "trajectory",
                json.dumps({"poses": [{"t": t, "q": q} for t, q in zip(t_ok, q_ok)]}).encode(),
                timeout=10,
            )
            assert err == [] and len(ok) == 1 and ok[0]["ok"] is True and "3 poses" in ok[0]["message"]
            wait_for(lambda: rt.pending_trajectory is not None, 30, "the loop to take the trajectory")
            assert rt.holding
            ok, err = get(s, key + "start", b'{"reason": "test"}')
            assert err == [] and len(ok) == 1 and ok[0]["ok"] is True
            res = join(rt, th, box)
        finally:
            if th is not None and th.is_alive():
                rt.request_stop("test failed")
                th.join(60)
            s.close()
            tele.stop()
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    assert commands.accepted == 2 and commands.rejected == 1 and commands.malformed == len(bad)
    ser = rt.series
    t = ser["t"]
    restart = np.nonzero(np.diff(t) < 0)[0]
    assert len(restart) == 1, "exactly one start"
    i0 = int(restart[0]) + 1
    print(f"\ncommand channel: held {i0} cycles, then the uploaded trajectory for {len(t) - i0}; {commands.stats()}")
    # before start: held at the arming pose, through all the refused requests
    assert i0 >= 1 + hold_cycles
    assert np.all(ser["q_des"][:i0] == hold_q)
    # after start: the uploaded trajectory, to its end
    ref = SplineTrajectory(t_ok, q_ok)
    qd, qdd, want = np.zeros(3), np.zeros(3), np.zeros(3)
    for i in range(i0, len(t)):
        ref.sample(t[i], want, qd, qdd)
        np.testing.assert_allclose(ser["q_des"][i], want, rtol=0, atol=1e-12)
    assert t[i0] == 0.0 and t[-1] >= 2.0 - 1e-9
    # and the robot moved along it (x: +8 cm commanded; this controller's slow gravity adaptation lets y sag)
    assert ser["q"][-1][0] - ser["q"][i0][0] > 0.02
