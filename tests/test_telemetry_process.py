"""Shared-memory ring and the telemetry publisher in a child process.

Every Zenoh session uses an explicit tcp/127.0.0.1 endpoint on a free port with scouting off; every telemetry
process started here is stopped in a fixture teardown (stop() ends it by PID if it does not exit), and the test
checks that its shared memory is gone.
"""

import json
import os
import socket
import threading
import time

import numpy as np
import pytest

from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype
from cdpr_rt.ipc.shm_ring import ShmEventQueue, ShmRing

RIG = "testrig"


def shm_exists(name) -> bool:
    return os.path.exists(f"/dev/shm/{name.lstrip('/')}")


@pytest.fixture
def rings():
    made = []

    def make(dtype, cap):
        r = ShmRing(dtype, cap)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            r.unlink()


# ---- the ring ----------------------------------------------------------------------------------------------
def test_shm_ring_order_wrap_and_drops_like_ring(rings):
    dt = make_sample_dtype(2, 2, 0)
    for r in (LocalRing(dt, 3), rings(dt, 3)):
        out = []
        results = [r.push_from(cycle=k, q=[k, -k]) for k in range(5)]
        assert results == [True, True, True, False, False]
        out += r.pop_batch()["cycle"].tolist()
        for k in range(5, 12):
            assert r.push_from(cycle=k)
            if k % 2:
                out += r.pop_batch()["cycle"].tolist()
        out += r.pop_batch()["cycle"].tolist()
        assert out == [0, 1, 2] + list(range(5, 12))
        assert r.pushed == 12 and r.dropped == 2 and len(r) == 0
        assert {k: v for k, v in r.stats().items() if k != "shared_memory"} == {
            "capacity": 3,
            "pushed": 12,
            "dropped": 2,
            "queued": 0,
            "consumed": 10,
        }


def test_shm_ring_uncommitted_invisible_views_preallocated(rings):
    r = rings(make_sample_dtype(1, 1, 0), 4)
    rec = r.push()
    rec["cycle"] = 7
    assert len(r.pop_batch()) == 0
    r.commit()
    assert r.pop_batch()["cycle"].tolist() == [7]
    with pytest.raises(RuntimeError):
        r.commit()
    ids = set()
    for _ in range(12):
        ids.add(id(r.push()))
        r.commit()
        r.pop_batch()
    assert len(ids) == 4
    with pytest.raises(ValueError):
        r.push_from(nonexistent=1)
    assert len(r) == 0


def test_attached_ring_sees_records_and_counters_unlink_removes_block():
    dt = make_sample_dtype(3, 4, 2)
    r = ShmRing(dt, 8)
    try:
        other = ShmRing.attach(**r.spec())
        for k in range(10):
            rec = r.push()
            rec["cycle"] = k
            rec["q"] = [k, 2 * k, 3 * k]
            r.commit()
        assert other.pushed == 10 and other.dropped == 2 and len(other) == 8
        buf = np.empty(5, dt)
        b = other.pop_batch(out=buf)
        assert b["cycle"].tolist() == [0, 1, 2, 3, 4] and b["q"][4].tolist() == [4, 8, 12]
        assert len(r) == 3 and r.consumed == 5  # the producer sees the consumer's tail
        other.close()
        assert other.pushed == 10  # counters survive close() (snapshot)
    finally:
        r.unlink()
    assert not shm_exists(r.name)
    assert r.pushed == 10 and r.dropped == 2
    r.unlink()  # idempotent


def test_spsc_across_threads_every_record_intact_or_counted(rings):
    dt = make_sample_dtype(3, 4, 8)
    r = rings(dt, 64)
    c = ShmRing.attach(**r.spec())
    n = 30_000
    received, bad = [], []
    done = threading.Event()

    def consumer():
        buf = np.empty(32, dt)
        while True:
            fin = done.is_set()
            b = c.pop_batch(out=buf)
            if len(b):
                k = b["cycle"].astype(np.int64)
                if not (np.all(b["q"] == k[:, None]) and np.all(b["theta_hat"] == -k[:, None])):
                    bad.append(k.tolist())
                received.append(k.copy())
            elif fin:
                return

    th = threading.Thread(target=consumer)
    th.start()
    try:
        for k in range(n):
            rec = r.push()
            rec["cycle"] = k
            rec["q"][:] = k
            rec["theta_hat"][:] = -k
            r.commit()
            if k % 50 == 0:
                time.sleep(0)
    finally:
        done.set()
        th.join(30)
        c.close()
    got = np.concatenate(received)
    assert not bad and np.all(np.diff(got) > 0)
    assert len(got) + r.dropped == n == r.pushed


def test_event_queue_roundtrip_drops_newest_and_truncates():
    q = ShmEventQueue(4)
    try:
        other = ShmEventQueue.attach(q.ring.name, q.maxlen)
        q.push("fault", "tension 3 above t_max", cable=3)
        q.push("fault", "x" * 5000)
        for i in range(4):
            q.push("state", f"s{i}")
        evs = other.pop_all()
        assert [e[1] for e in evs] == ["fault", "fault", "state", "state"]
        assert evs[0][2:] == ("tension 3 above t_max", {"cable": 3})
        assert evs[1][2].endswith("...") and len(evs[1][2]) < 1016 and evs[1][3] == {"truncated": True}
        assert [e[2] for e in evs[2:]] == ["s0", "s1"]
        assert q.dropped == 2 and other.dropped == 2 and q.pushed == 6 and other.pop_all() == []
        other.close()
    finally:
        q.unlink()
    assert not shm_exists(q.ring.name)


# ---- the process ---------------------------------------------------------------------------------------------
zenoh = pytest.importorskip("zenoh")
from cdpr_rt.telemetry.process import TelemetryProcess  # noqa: E402
from cdpr_rt.telemetry.receiver import Receiver  # noqa: E402
from cdpr_rt.telemetry.zenoh_session import open_session  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def tproc():
    started = []

    def make(dtype, cap=256, rates=None, **kw):
        ep = f"tcp/127.0.0.1:{free_port()}"
        tp = TelemetryProcess(dtype, cap, RIG, {"listen": [ep]}, rates, **kw)
        started.append(tp)
        tp.start()
        return tp, ep

    try:
        yield make
    finally:
        for tp in started:
            tp.stop()
            assert tp.proc is None or not tp.proc.is_alive()
            for shm in (tp.ring, tp.events):
                if shm is not None:
                    assert not shm_exists(shm.name)


def test_process_publishes_every_sample_and_events(tproc):
    dt = make_sample_dtype(3, 4, 2)
    tp, ep = tproc(dt, 512, {"state_hz": 0}, cpus=sorted(os.sched_getaffinity(0))[:1])
    assert tp.pid != os.getpid() and tp.is_alive()
    rx = Receiver([ep], RIG)
    try:
        rx.subscribe()
        assert tp.wait_for_subscribers(20) and tp.wait_for_subscribers(20, "events")
        for k in range(300):
            rec = tp.ring.push()
            rec["t"] = k * 1e-3
            rec["cycle"] = k
            rec["q"] = [k, 0.5, -k]
            tp.ring.commit()
            if k == 100:
                tp.events.push("fault", "tension 2 above t_max", cable=2)
            # paced by the child: the next sample only once it has taken this one, so that it never drains a
            # burst (which Zenoh, congestion control DROP, may drop in part) however the machine schedules it
            end = time.monotonic() + 20
            while tp.ring.consumed <= k and time.monotonic() < end:
                time.sleep(0.0002)
        c = tp.counters()
        assert c["error"] is None and c["alive"] and c["ring_pushed"] == 300
        tp.stop()
        cycles, qs, events = [], [], []
        end = time.monotonic() + 20
        while time.monotonic() < end and not any(e.get("kind") == "telemetry_end" for e in events):
            item = rx.poll(0.1)
            if item and item[0] == "state":
                cycles += item[2]["cycle"].tolist()
                qs += item[2]["q"].tolist()
            elif item and item[0] == "events":
                events.append(item[1])
        # every sample the child sent is intact and in order; what Zenoh (congestion control DROP) drops shows as
        # seq gaps, never as corruption
        end_ev = events[-1]
        assert end_ev["kind"] == "telemetry_end" and end_ev["sent"] == 300 and end_ev["last_seq"] == 299
        assert cycles == sorted(set(cycles)) and set(cycles) <= set(range(300)) and len(cycles) >= 200, cycles
        assert all(q == [k, 0.5, -k] for k, q in zip(cycles, qs))
        faults = [e for e in events if e["kind"] == "fault"]
        assert len(faults) == 1 and faults[0]["message"] == "tension 2 above t_max" and faults[0]["cable"] == 2
    finally:
        rx.close()
    c = tp.counters()  # the final counters, after stop()
    assert c["sent"] == c["drained"] == c["seq"] == 300 and c["dropped"] == 0 and tp.error is None
    assert c["events_sent"] >= 2
    assert tp.ring.pushed == 300  # still readable after the block is gone


def test_process_start_error_is_reported_and_cleaned_up():
    port = free_port()
    blocker = open_session(listen=[f"tcp/127.0.0.1:{port}"])  # the port is taken: the child cannot listen
    try:
        tp = TelemetryProcess(
            make_sample_dtype(3, 4, 2), 64, RIG, {"listen": [f"tcp/127.0.0.1:{port}"]}, start_timeout=60
        )
        with pytest.raises(RuntimeError, match="telemetry process failed to start"):
            tp.start()
        assert not tp.proc.is_alive()
        assert not shm_exists(tp.ring.name) and not shm_exists(tp.events.ring.name)
        tp.stop()  # idempotent
    finally:
        blocker.close()


def _get(s, key, payload, timeout=5.0):
    ok, err = [], []
    for r in s.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            ok.append(json.loads(r.ok.payload.to_bytes()))
        else:
            err.append(json.loads(r.err.payload.to_bytes()))
    return ok, err


def test_process_command_channel_validates_in_child_and_relays(tproc):
    from pathlib import Path

    from cdpr_rt.config import load_rig

    rig = load_rig(Path(__file__).resolve().parents[1] / "config" / "sim_planar4.toml")
    tp, ep = tproc(make_sample_dtype(3, 4, 2), command_rig=rig)
    assert tp.commands is not None and tp.commands.poll() is None
    s = open_session(connect=[ep])
    try:
        ok, err = _get(s, f"cdpr/{RIG}/cmd/start", b'{"reason": "test"}')
        assert ok and ok[0]["ok"] is True
        good = {"poses": [{"t": 0.0, "q": [0.0, 0.0, 0.0]}, {"t": 2.0, "q": [0.01, 0.0, 0.0]}]}
        ok, err = _get(s, f"cdpr/{RIG}/cmd/trajectory", json.dumps(good).encode())
        assert ok and ok[0]["message"] == "trajectory accepted (2 poses)", err
        far = {"poses": [{"t": 0.0, "q": [0.0, 0.0, 0.0]}, {"t": 0.1, "q": [50.0, 0.0, 0.0]}]}
        ok, err = _get(s, f"cdpr/{RIG}/cmd/trajectory", json.dumps(far).encode())
        assert ok == [] and err and err[0]["ok"] is False  # refused by the rig's validator, in the child
        ok, err = _get(s, f"cdpr/{RIG}/cmd/stop", b"not json")
        assert ok == [] and err
        cmds = []
        end = time.monotonic() + 10
        while len(cmds) < 2 and time.monotonic() < end:
            c = tp.commands.poll()
            if c is None:
                time.sleep(0.01)
            else:
                cmds.append(c)
        assert [c.kind for c in cmds] == ["start", "trajectory"] and cmds[0].args == {"reason": "test"}
        assert cmds[1].q.shape == (2, 3) and cmds[1].t.tolist() == [0.0, 2.0]
        assert tp.commands.poll() is None
        st = tp.counters()["commands"]
        assert st["accepted"] == 2 and st["rejected"] == 1 and st["malformed"] == 1 and st["pending"] == 0
    finally:
        s.close()
