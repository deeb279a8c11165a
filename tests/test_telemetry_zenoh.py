"""Telemetry over loopback Zenoh: fake 1 kHz producer -> TelemetryThread -> monitor / recorder / receivers.

Every session uses explicit tcp/127.0.0.1 endpoints on a free port with scouting off; every thread and
subprocess started here is stopped in a finally/fixture teardown, by PID.
"""

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from cdpr_rt.errors import ConfigError  # noqa: E402
from cdpr_rt.ipc.ring import LocalRing, make_sample_dtype  # noqa: E402
from cdpr_rt.sim.plots import make_figures  # noqa: E402
from cdpr_rt.telemetry import schema as wire  # noqa: E402
from cdpr_rt.telemetry.command import CommandChannel  # noqa: E402
from cdpr_rt.telemetry.decode import Decoder  # noqa: E402
from cdpr_rt.telemetry.publisher import EventQueue, TelemetryThread  # noqa: E402
from cdpr_rt.telemetry.receiver import Receiver  # noqa: E402
from cdpr_rt.telemetry.recorder import load_series  # noqa: E402
from cdpr_rt.telemetry.zenoh_session import config_dict, make_config, open_session  # noqa: E402
from tests.conftest import CliProc  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RIG = "testrig"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fill(rec, k):
    """Deterministic content of cycle k, checked on the receiving side."""
    rec["t"] = k * 1e-3
    rec["cycle"] = k
    rec["state"] = 3 if k >= 100 else 2
    rec["q"][:] = k * 1e-3 * np.arange(1, len(rec["q"]) + 1)
    rec["q_des"][:] = rec["q"] + 1e-3
    rec["e"][:] = -1e-3
    rec["tau_des"][:] = 50.0 + (k % 7)
    rec["tau_meas"][:] = 49.0 + (k % 7)
    rec["tau_m"][:] = 0.5
    rec["theta_hat"][:] = k * 1e-4
    rec["delta_hat"] = 0.25
    rec["cycle_us"] = 100 + (k % 13)
    rec["wake_late_us"] = 5.0


def produce(ring, start, n, period=1e-3):
    """1 kHz fake loop on absolute deadlines; returns the max duration of push+fill+commit (s)."""
    worst = 0.0
    t0 = time.perf_counter()
    for i in range(n):
        deadline = t0 + (i + 1) * period
        a = time.perf_counter()
        rec = ring.push()
        fill(rec, start + i)
        ring.commit()
        worst = max(worst, time.perf_counter() - a)
        d = deadline - time.perf_counter()
        if d > 0:
            time.sleep(d)
    return worst


class Procs:
    def __init__(self, tmpdir):
        self.tmpdir = tmpdir
        self.procs = []

    def start(self, *args):
        p = CliProc(args, self.tmpdir, len(self.procs))
        self.procs.append(p)
        return p

    def stop_all(self):
        for p in self.procs:
            p.kill()


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        ps.stop_all()


@pytest.fixture
def telemetry():
    started = []

    def make(ring, rates=None, **kw):
        port = free_port()
        tt = TelemetryThread(ring, RIG, {"listen": [f"tcp/127.0.0.1:{port}"]}, rates, **kw)
        tt.start()
        started.append(tt)
        return tt, f"tcp/127.0.0.1:{port}"

    try:
        yield make
    finally:
        for tt in started:
            tt.stop()


@pytest.fixture
def sessions():
    opened = []

    def make(endpoint):
        s = open_session(connect=[endpoint])
        opened.append(s)
        return s

    try:
        yield make
    finally:
        for s in opened:
            s.close()


# ---- configuration -----------------------------------------------------------------------------------------
def test_config_defaults_are_loopback_without_scouting():
    d = config_dict()
    assert d["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"] and d["connect"]["endpoints"] == []
    assert d["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert config_dict(connect="tcp/127.0.0.1:9")["listen"]["endpoints"] == []  # connector listens nowhere
    cfg = make_config(listen=["tcp/127.0.0.1:7000"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]


@pytest.mark.parametrize(
    "kw",
    [
        {"listen": ["127.0.0.1:7447"]},
        {"listen": ["tcp/127.0.0.1"]},
        {"connect": [7447]},
        {"listen": "tcp/127.0.0.1:99999"},
        {"mode": "router2"},
        {"mode": "client", "connect": ["tcp/127.0.0.1:1"], "listen": ["tcp/127.0.0.1:2"]},
        {"mode": "client"},
    ],
)
def test_config_rejects_bad_endpoints(kw):
    with pytest.raises(ConfigError) as ei:
        config_dict(**kw)
    assert ei.value.key in ("telemetry.listen", "telemetry.connect", "telemetry.mode")


def _listening_addrs(port):
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _rem, st = line.split()[1:4]
            addr, p = local.split(":")
            if int(p, 16) == port and st == "0A":
                out.append(addr)
    return out


def test_session_listens_on_loopback_only():
    port = free_port()
    s = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    try:
        assert _listening_addrs(port) == ["0100007F"]  # 127.0.0.1, nothing on 0.0.0.0 or ::
    finally:
        s.close()


# ---- end to end ----------------------------------------------------------------------------------------------
def _read_mcap(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        r = make_reader(fh)
        msgs = {}
        for schema, channel, message in r.iter_messages():
            msgs.setdefault(channel.topic, []).append((schema, channel, message))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return msgs, meta


def test_1khz_stream_recorded_completely_and_monitored(telemetry, procs, tmp_path):
    n = 2000
    ring = LocalRing(make_sample_dtype(3, 4, 6), 1024)
    events = EventQueue()
    tt, ep = telemetry(ring, {"state_hz": 0}, events=events, config={"rig": {"name": RIG}})
    out = tmp_path / "rec.mcap"
    rec = procs.start("record", "--connect", ep, "--rig", RIG, "--out", str(out), "--until-end")
    assert tt.wait_for_subscribers(30) and tt.wait_for_subscribers(30, key="events"), "recorder not matched"
    mon = procs.start("monitor", "--connect", ep, "--json", "--count", "100", "--timeout", "120")
    # both subscribed before the stream starts (a loaded machine may take many seconds to start a CLI)
    rec.wait_subscribed(120)
    mon.wait_subscribed(120)
    events.push("fault", "tension 2 above t_max", cable=2)
    worst = produce(ring, 0, n)
    tt.stop()
    rec_out, rec_err = rec.communicate(timeout=180)
    mon_out, mon_err = mon.communicate(timeout=180)
    assert rec.returncode == 0, rec_err
    assert mon.returncode == 0, mon_err
    summary = json.loads(rec_out.strip().splitlines()[-1])
    print(
        f"\n1 kHz stream: sent {tt.sent}, recorded {summary['samples']}, ring dropped {ring.dropped}, "
        f"max push+fill {worst * 1e6:.0f} us"
    )

    # the publisher's accounting
    assert ring.dropped == 0 and tt.put_errors == 0 and tt.decimated == 0
    assert tt.sent == n and tt.seq == n
    # the recording has every sample the publisher sent, in order
    assert summary["samples"] == tt.sent and summary["gaps"] == 0 and summary["malformed"] == 0
    assert summary["first_seq"] == 0 and summary["last_seq"] == n - 1
    msgs, meta = _read_mcap(out)
    states = msgs[f"cdpr/{RIG}/state"]
    assert len(states) == n
    seqs = [json.loads(m.data)["seq"] for _, _, m in states]
    assert seqs == list(range(n))
    d = json.loads(states[1234][2].data)
    assert d["cycle"] == 1234 and d["state_name"] == "running"
    assert d["q"] == pytest.approx([1.234, 2.468, 3.702]) and d["tau_des"] == [50.0 + 1234 % 7] * 4
    assert d["e_norm"] == pytest.approx(np.sqrt(3) * 1e-3)
    assert states[0][0].encoding == "jsonschema" and states[0][1].message_encoding == "json"
    schema_doc = json.loads(meta[f"cdpr_rt.telemetry_schema.{tt.schema_id}"]["schema"])
    assert schema_doc["record"]["itemsize"] == ring.dtype.itemsize
    evs = [json.loads(m.data) for _, _, m in msgs[f"cdpr/{RIG}/events"]]
    kinds = [e["kind"] for e in evs]
    assert "fault" in kinds and "telemetry_end" in kinds
    assert any(e["kind"] == "state" and e["message"] == "armed -> running" and e["cycle"] == 100 for e in evs)
    assert next(e for e in evs if e["kind"] == "fault")["cable"] == 2
    assert len(msgs[f"cdpr/{RIG}/stats"]) >= 1

    # the monitor printed 100 consecutive, correctly decoded samples
    lines = [json.loads(x) for x in mon_out.strip().splitlines()]
    assert len(lines) == 100
    s0 = lines[0]["seq"]
    assert [x["seq"] for x in lines] == list(range(s0, s0 + 100))
    for x in lines:
        assert x["cycle"] == x["seq"] and x["t"] == pytest.approx(x["cycle"] * 1e-3)
        assert x["tau_meas"] == [49.0 + x["cycle"] % 7] * 4

    # figures from the recording: the CLI, and cdpr_rt.sim.plots on the series read back
    from cdpr_rt.cli import main

    figdir = tmp_path / "figs"
    assert main(["plot", str(out), "--out", str(figdir)]) == 0
    assert list(figdir.glob("*.png"))
    series = load_series(out)
    assert series["q"].shape == (n, 3) and series["e_norm"].shape == (n,)
    files = make_figures(series, tmp_path / "direct")
    assert sorted(f.name for f in files) == ["error_norm.png", "estimates.png", "tensions.png", "xy_path.png"]
    assert sorted(f.name for f in files) == sorted(f.name for f in figdir.glob("*.png"))
    assert all(f.stat().st_size > 1000 for f in files)


def test_state_decimated_to_100hz_with_consecutive_seq(telemetry):
    ring = LocalRing(make_sample_dtype(3, 4, 2), 4096)
    tt, ep = telemetry(ring)  # default rates: state 100 Hz
    rx = Receiver([ep], RIG)
    try:
        rx.subscribe()
        assert tt.wait_for_subscribers(20)
        for k in range(1000):  # t = 0 .. 0.999 s at 1 kHz, pushed at full speed
            fill(ring.push(), k)
            ring.commit()
        tt.stop()
        got = []
        end = time.monotonic() + 20
        while time.monotonic() < end and len(got) < 100:
            item = rx.poll(0.1)
            if item and item[0] == "state":
                got.extend(item[2]["cycle"].tolist())
        assert tt.sent == 100 and tt.decimated == 900 and ring.dropped == 0
        assert got == list(range(0, 1000, 10))
        assert rx.decoder.gaps == 0 and rx.decoder.next_seq == 100
    finally:
        rx.close()


def test_status_and_schema_queryables(telemetry, sessions):
    ring = LocalRing(make_sample_dtype(3, 4, 2), 64)
    tt, ep = telemetry(ring, config={"control": {"period": 0.001}})
    s = sessions(ep)
    st = [json.loads(r.ok.payload.to_bytes()) for r in s.get(f"cdpr/{RIG}/status", timeout=5) if r.ok]
    assert len(st) == 1
    assert st[0]["rig"] == RIG and st[0]["schema_id"] == tt.schema_id and st[0]["config"]["control"]
    assert st[0]["telemetry"]["sent"] == 0 and st[0]["commands"]["enabled"] is False
    sch = [r.ok for r in s.get("cdpr/*/schema", timeout=5) if r.ok]
    assert [str(x.key_expr) for x in sch] == [f"cdpr/{RIG}/schema"]
    dec = Decoder()
    assert dec.set_schema(sch[0].payload.to_bytes()) and dec.schema.dtype == ring.dtype


def test_slow_subscriber_loses_samples_counted_producer_never_blocks(telemetry, sessions):
    """A subscriber that stalls: Zenoh (congestion control DROP) drops, the receiver counts the gap, the ring
    never overflows and push() stays cheap."""
    ring = LocalRing(make_sample_dtype(3, 4, 2000), 4096)  # 16 kB records: 16 MB/s at 1 kHz
    tt, ep = telemetry(ring, {"state_hz": 0})
    s = sessions(ep)
    dec = Decoder()
    for r in s.get(f"cdpr/{RIG}/schema", timeout=5):
        dec.set_schema(r.ok.payload.to_bytes())
    gate = threading.Event()
    lock = threading.Lock()

    def slow(sample):
        gate.wait()  # stalled consumer: Zenoh's receive path stops reading
        with lock:
            dec.decode(sample.payload)

    sub = s.declare_subscriber(f"cdpr/{RIG}/state", slow)
    try:
        assert tt.wait_for_subscribers(20)
        worst1 = produce(ring, 0, 2000)
        gate.set()
        worst2 = produce(ring, 2000, 300)
        end = time.monotonic() + 30
        while time.monotonic() < end and (len(ring) or tt.sent < 2300):
            time.sleep(0.05)
        while time.monotonic() < end:
            with lock:
                if dec.next_seq == tt.sent:
                    break
            time.sleep(0.05)
        with lock:
            received, gaps, nxt = dec.received, dec.gaps, dec.next_seq
    finally:
        gate.set()
        sub.undeclare()
    worst = max(worst1, worst2)
    print(
        f"\nslow subscriber: sent {tt.sent}, received {received}, gaps {gaps}, ring dropped {ring.dropped}, "
        f"max push+fill {worst * 1e6:.0f} us"
    )
    assert tt.sent == 2300 and ring.dropped == 0 and tt.put_errors == 0
    assert gaps > 0 and received < tt.sent
    assert nxt == tt.sent and received + gaps == tt.sent  # every seq either arrived or is a counted gap
    assert worst < 1.0  # very generous: never blocked on the network


def test_malformed_messages_on_every_subscribed_key(telemetry, procs, tmp_path):
    """Garbage on state/stats/events/schema (published from the rig's own session, so it reaches every
    subscriber in order): monitor and recorder count it, keep running, and decode the real samples."""
    ring = LocalRing(make_sample_dtype(3, 4, 6), 1024)
    tt, ep = telemetry(ring, {"state_hz": 0})
    out = tmp_path / "m.mcap"
    rec = procs.start("record", "--connect", ep, "--out", str(out), "--until-end")
    assert tt.wait_for_subscribers(30)
    mon = procs.start("monitor", "--connect", ep, "--rig", RIG, "--json", "--count", "300", "--timeout", "60")
    s = tt._session
    good = wire.encode_records(tt.schema_id, 0, np.zeros(1, ring.dtype))
    garbage = {
        "state": [
            b"",
            b"CR",
            b"XX" + good[2:],
            good[:-3],
            wire.encode_records(tt.schema_id ^ 5, 0, np.zeros(1, ring.dtype)),
        ],
        "stats": [b"\xff\x00", b"[1, 2]"],
        "events": [b"null", b"{bad json"],
        "schema": [b"{}", b"\x00" * 10],
    }

    def spray():
        for leaf, payloads in garbage.items():
            for p in payloads:
                s.put(wire.key(RIG, leaf), p)

    # garbage every 10 samples until the monitor has printed its 300 lines (it joins late; no sleeps)
    k = 0
    end = time.monotonic() + 120
    while (k < 1000 or mon.poll() is None) and time.monotonic() < end:
        spray()
        produce(ring, k, 10)
        k += 10
    tt.stop()
    rec_out, rec_err = rec.communicate(timeout=60)
    mon_out, mon_err = mon.communicate(timeout=60)
    assert rec.returncode == 0, rec_err
    assert mon.returncode == 0, mon_err
    summary = json.loads(rec_out.strip().splitlines()[-1])
    c = summary["counters"]
    assert summary["samples"] == tt.sent == k and summary["gaps"] == 0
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
        assert c.get(f"malformed.{reason}", 0) >= 1, (reason, c)
    assert summary["malformed"] == sum(v for k, v in c.items() if k.startswith("malformed."))
    lines = [json.loads(x) for x in mon_out.strip().splitlines()]
    assert len(lines) == 300 and all(x["cycle"] == x["seq"] for x in lines)
    assert [x["seq"] for x in lines] == list(range(lines[0]["seq"], lines[0]["seq"] + 300))
    msum = json.loads(mon_err.strip().splitlines()[-1])["monitor_summary"]
    assert msum["malformed"] >= 1 and msum["received"] >= 300 and lines[-1]["rx_malformed"] >= 1


def test_monitor_live_view(telemetry, procs):
    ring = LocalRing(make_sample_dtype(3, 4, 2), 1024)
    tt, ep = telemetry(ring, {"state_hz": 50})
    mon = procs.start("monitor", "--connect", ep, "--timeout", "4", "--refresh", "0.1")
    # the monitor declares its subscribers one by one: the event is pushed only once the events one matched too
    assert tt.wait_for_subscribers(30) and tt.wait_for_subscribers(30, key="events")
    tt.events.push("fault", "cable 1 slack")
    produce(ring, 0, 1500)
    out, err = mon.communicate(timeout=60)
    assert mon.returncode == 0, err
    last = out.strip().split("cdpr-rt monitor")[-1]
    assert f"rig={RIG}" in last and "state running" in last and "|e|" in last and "tau_meas" in last
    assert "[fault] cable 1 slack" in out and "armed -> running" in out


# ---- command channel ----------------------------------------------------------------------------------------
def _get(s, key, payload, timeout=1.5):
    ok, err = [], []
    for r in s.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            ok.append(json.loads(r.ok.payload.to_bytes()))
        else:
            err.append(r.err.payload.to_bytes())
    return ok, err


def test_command_channel_off_declares_nothing(telemetry, sessions):
    ring = LocalRing(make_sample_dtype(3, 4, 2), 64)
    commands = CommandChannel(enabled=False)
    tt, ep = telemetry(ring, commands=commands)
    s = sessions(ep)
    assert _get(s, f"cdpr/{RIG}/status", None, timeout=5)[0]  # the link works
    for kind in ("start", "stop", "trajectory"):
        ok, err = _get(s, f"cdpr/{RIG}/cmd/{kind}", b"{}")
        assert ok == [] and err == []
    ok, err = _get(s, f"cdpr/{RIG}/cmd/**", b'{"poses": [{"t": 0, "q": [0, 0, 0]}]}')
    assert ok == [] and err == []
    s.put(f"cdpr/{RIG}/cmd/start", b"{}")
    assert commands.poll() is None and commands.accepted == 0 and commands.pending() == 0


def test_command_channel_on_validates_and_queues(telemetry, sessions):
    ring = LocalRing(make_sample_dtype(3, 4, 2), 64)

    def validator(t, q):
        return (t[-1] <= 10.0, f"trajectory too long: ends at {t[-1]} s" if t[-1] > 10 else "ok")

    commands = CommandChannel(enabled=True, trajectory_validator=validator, dof=3)
    tt, ep = telemetry(ring, commands=commands)
    s = sessions(ep)
    ok, err = _get(s, f"cdpr/{RIG}/cmd/start", b'{"reason": "test"}', timeout=5)
    assert len(ok) == 1 and ok[0]["ok"] is True and err == []
    traj = {"poses": [{"t": 0.0, "q": [0, 0, 0]}, {"t": 1.0, "q": [0.1, 0.0, 0.0]}]}
    ok, err = _get(s, f"cdpr/{RIG}/cmd/trajectory", json.dumps(traj).encode(), timeout=5)
    assert ok and ok[0]["message"] == "trajectory accepted (2 poses)"
    traj["poses"].append({"t": 20.0, "q": [0, 0, 0]})
    ok, err = _get(s, f"cdpr/{RIG}/cmd/trajectory", json.dumps(traj).encode(), timeout=5)
    assert ok == [] and json.loads(err[0]) == {"ok": False, "error": "trajectory too long: ends at 20.0 s"}
    for junk in (b"\xff\xfe", b"[]", b'{"poses": "x"}', b"{" * 1000):
        ok, err = _get(s, f"cdpr/{RIG}/cmd/trajectory", junk, timeout=5)
        assert ok == [] and json.loads(err[0])["ok"] is False
    ok, err = _get(s, f"cdpr/{RIG}/cmd/stop", b"not json", timeout=5)
    assert ok == [] and err
    assert commands.accepted == 2 and commands.rejected == 1 and commands.malformed == 5
    cmds = [commands.poll(), commands.poll(), commands.poll()]
    assert [c.kind for c in cmds[:2]] == ["start", "trajectory"] and cmds[2] is None
    assert cmds[0].args == {"reason": "test"} and cmds[1].q.shape == (2, 3)


# ---- CLI argument errors --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, msg",
    [
        (["monitor", "--connect", "127.0.0.1:7447"], "bad endpoint"),
        (["monitor", "--connect", "tcp/127.0.0.1:7447", "--json", "--count", "0"], "positive integer"),
        (["monitor", "--connect", "tcp/127.0.0.1:7447", "--rig", "a/b"], "key expression"),
        (["record", "--connect", "tcp/127.0.0.1:7447", "--out", "x.mcap", "--duration", "-1"], "positive number"),
        (["record", "--connect", "tcp/127.0.0.1:7447"], "--out"),
    ],
)
def test_cli_bad_arguments(argv, msg, capsys):
    from cdpr_rt.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert msg in capsys.readouterr().err


def test_cli_semantic_errors(tmp_path, capsys):
    from cdpr_rt.cli import main

    assert main(["monitor", "--connect", "tcp/127.0.0.1:7447", "--count", "3"]) == 2
    assert "--count needs --json" in capsys.readouterr().err
    assert main(["record", "--connect", "tcp/127.0.0.1:7447", "--out", str(tmp_path / "x.txt")]) == 2
    assert "expected a .mcap" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "missing.mcap"), "--out", str(tmp_path)]) == 2
    assert "no such recording" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"garbage" * 10)
    assert main(["plot", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable MCAP" in capsys.readouterr().err


def test_monitor_with_nothing_listening_fails_cleanly(procs):
    p = procs.start("monitor", "--connect", f"tcp/127.0.0.1:{free_port()}", "--json", "--count", "1", "--timeout", "2")
    out, err = p.communicate(timeout=60)
    assert p.returncode in (1, 2) and "Traceback" not in err and ("no rig" in err or "cannot open" in err)


def test_receiver_keeps_the_order_of_messages_across_keys(sessions):
    """Messages published on different keys reach ``Receiver.poll`` in the order they were published (one
    link delivers them in order; zenoh-python's default would run each subscriber's callback on its own thread
    and could queue an ``events`` message before a ``stats`` one published ahead of it)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    pub_s = open_session(listen=[ep])
    try:
        block = zenoh.CongestionControl.BLOCK
        pubs = {
            leaf: pub_s.declare_publisher(f"cdpr/{RIG}/{leaf}", congestion_control=block)
            for leaf in ("stats", "events")
        }
        with Receiver([ep], rig=RIG) as rx:
            rx.subscribe()
            end = time.monotonic() + 30
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < end, "the receiver did not subscribe"
                time.sleep(0.01)
            n = 3000
            for i in range(n):
                leaf = ("stats", "events")[i % 2]
                pubs[leaf].put(json.dumps({"i": i}))
            got = []
            while len(got) < n:
                item = rx.poll(30)
                assert item is not None, f"{len(got)} of {n} messages arrived"
                got.append((item[0], item[1]["i"]))
        assert [i for _, i in got] == list(range(n))
        assert all(leaf == ("stats", "events")[i % 2] for leaf, i in got)
    finally:
        pub_s.close()
